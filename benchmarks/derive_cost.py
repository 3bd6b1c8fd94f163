"""First-use cost of the generated right-hand side: the derivation (jaxpr -> SymPy -> sources) of each common
configuration, and the C compile of its kernel library, from an empty cache.

    .venv/bin/python benchmarks/derive_cost.py [--systems nhh,nhnh] [--modes dynamic,kinematic]
        [--coriolis christoffel,alternative] [--models exact,mismatched] [--no-compile]

Each configuration runs in a fresh process (SymPy's and jaxmm's in-process caches empty) with a fresh cache
directory; derive_s is the time jaxmm.fields.closed_form_of takes (tracing included), compile_s the time
building the C library (the field's kernels and the multi-step ones) takes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, tempfile, time
import jax
jax.config.update("jax_enable_x64", True)
import jaxmm
from jaxmm import fields
from jaxmm.runtime import Settings
from jaxmm.summaries import SummaryConfig
name, mode, coriolis, model, compile_ = sys.argv[1:6]
S = jaxmm.get_system(name)
st = Settings(cache_dir=tempfile.mkdtemp())
g, p, t = S.paper_gains(), S.Params(), S.paper_task()
n = p if model == "exact" else type(p)(**{**{f: getattr(p, f) for f in p.__dataclass_fields__}, "m_p": 12.0})
ex = (S.paper_state(), (g, p, n, t))
kw = dict(mode=mode, coriolis=coriolis, correction=True, exact_model=model == "exact", example=ex, settings=st)
t0 = time.perf_counter()
fields.closed_form_of(S, **kw)
t1 = time.perf_counter()
if compile_ == "1":
    fields.generated_field(S, **kw, backend="c", summary=(SummaryConfig(), 1e-6, 0.0))
t2 = time.perf_counter()
print(json.dumps(dict(system=name, mode=mode, coriolis=coriolis, model=model, derive_s=t1 - t0,
                      compile_s=t2 - t1 if compile_ == "1" else None)))
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", default="nhh,nhnh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--coriolis", default="christoffel,alternative")
    ap.add_argument("--models", default="exact,mismatched")
    ap.add_argument("--no-compile", action="store_true")
    a = ap.parse_args()
    rows = []
    for combo in itertools.product(a.systems.split(","), a.modes.split(","), a.coriolis.split(","),
                                   a.models.split(",")):  # fmt: skip
        with tempfile.TemporaryDirectory():
            out = subprocess.run([sys.executable, "-c", CHILD, *combo, "0" if a.no_compile else "1"],
                                 capture_output=True, text=True, check=True)  # fmt: skip
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(r)
        comp = "" if r["compile_s"] is None else f", compile {r['compile_s']:.1f} s"
        head = f"{r['system']:5s} {r['mode']:9s} {r['coriolis']:11s} {r['model']:10s}"
        print(f"{head}: derive {r['derive_s']:.1f} s{comp}", flush=True)
    print(f"max derive {max(r['derive_s'] for r in rows):.1f} s over {len(rows)} configurations")


if __name__ == "__main__":
    main()
