"""`jaxmm sweep` of the 64 x 64 ROA map, warm, in fresh processes: source trees against each other, beside the floor.

    .venv/bin/python benchmarks/cli_ab.py --tree new=. --tree base=/tmp/base_checkout [--rounds 4] [--roa 64]
        [--roa-t 20] [--no-report] [--dir DIR]

``--tree LABEL=PATH`` (repeatable): a source tree whose ``jaxmm`` package the sweep imports (``PYTHONPATH=PATH``
ahead of the installed one; a ``git worktree add /tmp/base COMMIT`` checkout, say), all run by this virtual
environment's Python. Each tree gets its own cache directory (``$JAXMM_CACHE_DIR``), warmed by one sweep first.
Then ``--rounds`` rounds, each: the floor once (:mod:`targets`' ROA floor: the (nh,nh) dynamic formulas in plain C,
the fastest vector width, 2 threads, scaled to the sweep's rollout-steps), then one warm ``jaxmm sweep FILE --out
DIR -q`` per tree (the report included unless ``--no-report``), the trees' order reversed every other round.
Printed per round: each sweep's wall time and its ratio to that round's floor; at the end, minima and medians.
The host's noise (15-40 % between runs minutes apart on these shared machines) moves whole rounds: compare trees
within a round, and ratios rather than seconds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))
import targets  # noqa: E402  (the ROA spec and floor; imports jaxmm, which the floor's code generator needs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", action="append", required=True, metavar="LABEL=PATH")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--roa", type=int, default=64)
    ap.add_argument("--roa-t", type=float, default=20.0)
    ap.add_argument("--no-report", action="store_true", help="time `jaxmm sweep --no-report`")
    ap.add_argument("--dir", help="working directory (default: a temporary one, removed)")
    a = ap.parse_args()
    trees = []
    for item in a.tree:
        label, sep, path = item.partition("=")
        if not sep or not os.path.isdir(os.path.join(path, "jaxmm")):
            ap.error(f"--tree {item!r}: expected LABEL=PATH with PATH/jaxmm a package directory")
        trees.append((label, path))
    extra = ["--no-report"] if a.no_report else []
    with tempfile.TemporaryDirectory() as tmp:
        d = a.dir or tmp
        os.makedirs(d, exist_ok=True)
        spec = os.path.join(d, "roa.toml")
        with open(spec, "w") as f:
            f.write(targets.ROA_SPEC.format(n=a.roa, t=a.roa_t))
        from jaxmm.fastpath import c

        floor_once = targets.roa_floor(a.roa, a.roa_t, d, list(c.lane_widths()))
        print(f"# {targets.floor.cpu_info()}; `jaxmm sweep` {'--no-report' if a.no_report else 'with the report'}")
        run = {label: 0 for label, _ in trees}

        def once(label, path):
            run[label] += 1
            out = os.path.join(d, f"out_{label}_{run[label]}")
            return targets.cli_sweep(spec, out, os.path.join(d, f"cache_{label}"), extra, tree=path)

        for label, path in trees:
            print(f"warming {label}'s caches: {once(label, path):.1f} s", flush=True)
        walls, floors = {label: [] for label, _ in trees}, []
        for r in range(a.rounds):
            fl = floor_once()
            floors.append(fl)
            line = [f"floor {fl:.2f} s"]
            for label, path in trees if r % 2 == 0 else trees[::-1]:
                w = once(label, path)
                walls[label].append((w, w / fl))
                line.append(f"{label} {w:.1f} s ({w / fl:.2f}x)")
            print(f"round {r}: " + ", ".join(line), flush=True)
        print(f"floor: min {min(floors):.2f} s, median {statistics.median(floors):.2f} s")
        for label, v in walls.items():
            ratios = [x for _, x in v]
            print(f"{label}: min {min(w for w, _ in v):.1f} s, median {statistics.median(w for w, _ in v):.1f} s; "
                  f"ratio to its round's floor {min(ratios):.2f}-{max(ratios):.2f}x, median "
                  f"{statistics.median(ratios):.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
