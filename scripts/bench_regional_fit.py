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
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="results/demo/views")
    ap.add_argument("--optimize", default="results/demo/optimize")
    ap.add_argument("--bases", default="models/texture")
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")))
    args = ap.parse_args()

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "regional-fit"
        for _ in range(args.runs):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            p = subprocess.run([args.hifihead, "regional-fit", args.views, args.optimize, "--out", str(out),
                                "--bases", args.bases, "--model", args.model],
                               capture_output=True, text=True, env=os.environ.copy())
            wall = time.perf_counter() - t
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                sys.exit(f"regional-fit failed ({p.returncode}):\n{p.stderr}")
            doc = json.loads((out / "regional-fit.json").read_text())
            cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            runs.append((wall, doc["timings"], cpu))
    best = min(runs, key=lambda r: r[0])
    print(f"regional-fit {args.views} ({doc['resolution']['lo']} -> {doc['resolution']['hi']} px): best of {args.runs}")
    print(f"  wall (whole command) {best[0]:.2f} s  (cpu {best[2]:.2f} s)   all: " + ", ".join(f"{r[0]:.2f}" for r in runs))
    print("  stage breakdown (best run): " + ", ".join(f"{k} {v:.2f}" for k, v in best[1].items()))
    print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
