"""Benchmark ``hifihead fit-init``: best of N runs of the whole command (wall, incl. Python
start-up, imports, model loading and writing) and of the stage's own ``timings.total_s``.

    .venv/bin/python scripts/bench_fit_init.py [--views results/demo/views] [--model models/ict] [--runs 3]

Also prints the CPU time (user + sys) of the best run and the stage's timing breakdown. The
target (issue 6): under 2 s for 4 views on 2 cores. On a machine shared with other jobs,
compare CPU times as well as wall times.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import benchlib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="results/demo/views")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--albedo", default="", help="albedo model package (the workflow passes models/albedo)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")),
                    help="the hifihead executable to time")
    args = ap.parse_args()

    extra = ["--albedo", args.albedo] if args.albedo else []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit-init"
        runs = benchlib.time_command([args.hifihead, "fit-init", args.views, "--out", out, "--model", args.model,
                                      *extra], out / "fit-init.json", args.runs, "fit-init")
    benchlib.summary(f"fit-init {args.views}", runs)


if __name__ == "__main__":
    main()
