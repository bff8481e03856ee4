"""Benchmark ``hifihead rig``: best of N runs of the whole command (wall, incl. Python
start-up, imports, model loading and writing) and of the stage's own ``timings.total_s``.

    .venv/bin/python scripts/bench_rig.py [--head results/demo/head] [--model models/ict]
                                          [--method additive] [--runs 3]

Without --head (complete-head not run yet), a head folder is made as tests/test_rig.py makes
its fixture (a random identity of the model). Prints the CPU time (user +
sys) of the best run and the stage's breakdown. Target (issue 12): rig <= 2 s on 2 cores. On
a machine shared with other jobs, compare CPU times as well as wall times.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import benchlib

REPO = Path(__file__).resolve().parents[1]


def fixture_head(folder: Path, model_dir: str) -> Path:
    sys.path[:0] = [str(REPO / "tools"), str(REPO / "tests")]
    import numpy as np

    from hifihead.model import package
    from test_rig import write_head

    model = package.load(model_dir)
    return write_head(folder, model.shape(np.random.default_rng(0).standard_normal(len(model.identity))), model)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--head", default="")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--method", default="additive", choices=["additive", "deformation-transfer"])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")),
                    help="the hifihead executable to time")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        head = args.head or str(fixture_head(Path(tmp) / "head", args.model))
        out = Path(tmp) / "rig"
        runs = benchlib.time_command([args.hifihead, "rig", head, "--out", out, "--model", args.model,
                                      "--method", args.method], out / "rig.json", args.runs, "rig")
    benchlib.summary(f"hifihead rig ({args.method}, {args.head or 'fixture head'})", runs)


if __name__ == "__main__":
    main()
