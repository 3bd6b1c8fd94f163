"""What the sweep tests share: tiny sweep specs, the in-process CLI and comparisons of stores (the fixtures that
use them are in conftest.py)."""

from __future__ import annotations

import contextlib
import io
import sys
import textwrap
from pathlib import Path

import numpy as np

from jaxmm import cli

ROOT = Path(__file__).resolve().parents[1]
SWEEPS_DIR = ROOT / "sweeps"

# The shared configuration of the in-process sweeps (one compile). The summary
# settings are chosen so that the checked metrics are non-trivial: tol (TOL) is
# crossed mid-run by some error (an interior settling time), and tail_start
# puts the rate fit's start between two samples (t_tail = 0.12963 s, dt = 1 ms),
# so which samples enter the fit does not hinge on the last bit of k * dt.
HEADER = """
[sweep]
system = "{system}"
mode = "dynamic"
t_final = 0.3
dt = 1e-3
chunk_size = 2

[summary]
tol = {tol}
tail_start = 0.4321
"""
# (nh,nh): the arm error (Lambda = 8 I) crosses 0.05 at ~0.1 s; (nh,h) moves slowly in 0.3 s and
# its platform error crosses 0.122 at ~0.2 s in half of the runs.
TOL = {"nhnh": 0.05, "nhh": 0.122}


def header(system: str) -> str:
    return HEADER.format(system=system, tol=TOL[system])


# 2 x 2 grid x 2 Monte-Carlo samples = 8 runs in 4 chunks of 2.
BODY = {
    "nhnh": """
[set]
"init.theta_err" = 0.1
"gains.Lambda" = 8.0
"x0.v" = 1.0

[[axis]]
key = "gains.k3"
values = [-2.0, 1.0]

[[axis]]
key = "x0.th1"
lin = [-0.1, 0.1, 2]

[montecarlo]
samples = {samples}
seed = 7

[montecarlo.box]
"init.l" = [-0.3, 0.3]
""",
    "nhh": """
[set]
"init.theta_err" = 0.1

[[axis]]
key = "gains.Kd"
values = [1.0, 3.0]

[[axis]]
key = "x0.th2"
lin = [0.6, 0.75, 2]

[montecarlo]
samples = {samples}
seed = 7

[montecarlo.box]
"init.l" = [-0.3, 0.3]
""",
}
THETA_ERR = 0.1  # the [set] init.theta_err above


def spec_text(system: str, samples: int = 2) -> str:
    return "# test sweep\n" + header(system) + BODY[system].format(samples=samples)


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def run_cli(argv):
    """(exit status, stdout, stderr) of one in-process run of the command line."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def sweep_cli(spec_path, out, *extra):
    return run_cli(["sweep", spec_path, "--out", out, "--no-report", "-q", *extra])


def as_runs(ds, spec, name):
    """Metric ``name`` as (n_runs, *trailing dims) (the store's C-order layout flattened back)."""
    v = ds[name].values
    return v.reshape(spec.n_runs, *v.shape[len(spec.dims) :])


def assert_same_results(a, b):
    """Two opened stores hold the same metrics, bit for bit, on the same coordinates."""
    assert set(a.data_vars) == set(b.data_vars)
    for k in a.data_vars:
        assert a[k].dims == b[k].dims and a[k].dtype == b[k].dtype, k
        assert a[k].values.tobytes() == b[k].values.tobytes(), f"{k} differs"
    for c in a.coords:
        np.testing.assert_array_equal(a[c].values, b[c].values)


def marker_indices(out: Path) -> set[int]:
    d = out / "chunks"
    return {int(p.name) for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


# Tiny specs the validation and outcome tests build on.
SWEEP = """
[sweep]
system = "nhnh"
t_final = 0.2
chunk_size = 2
"""
AXIS = """
[[axis]]
key = "gains.K2"
values = [1.0, 2.0]
"""


def _axis(key="gains.K2", spec="values = [1.0, 2.0]", extra=""):
    return f'\n[[axis]]\nkey = "{key}"\n{spec}\n{extra}\n'


def _mc(box='"init.l" = [-1.0, 1.0]', head="samples = 3\nseed = 0"):
    return f"\n[montecarlo]\n{head}\n[montecarlo.box]\n{box}\n"


NHH_SWEEP = SWEEP.replace('"nhnh"', '"nhh"')


def _console_script():
    exe = Path(sys.executable).with_name("jaxmm")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "jaxmm.cli"]
