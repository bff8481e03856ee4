"""Benchmark ``hifihead regional-fit``: best of N runs of the whole command (wall, incl. Python
start-up, imports, loading the bases and writing 2K EXR + PNG maps), its CPU time, and the
stage's own ``timings`` breakdown.

    .venv/bin/python scripts/bench_regional_fit.py [--views results/demo/views]
        [--optimize results/demo/optimize] [--bases models/texture] [--model models/ict] [--runs 3]

Target (issue 11): <= 3 s on 2 cores. On a machine shared with other jobs compare the CPU
times (user + sys of the child) as well as wall times; the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import benchlib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="results/demo/views")
    ap.add_argument("--optimize", default="results/demo/optimize")
    ap.add_argument("--bases", default="models/texture")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")))
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "regional-fit"
        runs = benchlib.time_command([args.hifihead, "regional-fit", args.views, args.optimize, "--out", out,
                                      "--bases", args.bases, "--model", args.model],
                                     out / "regional-fit.json", args.runs, "regional-fit")
        res = json.loads((out / "regional-fit.json").read_text())["resolution"]
    benchlib.summary(f"regional-fit {args.views} ({res['lo']} -> {res['hi']} px)", runs)


if __name__ == "__main__":
    main()
