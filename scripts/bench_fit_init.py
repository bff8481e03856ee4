"""Benchmark ``hifihead fit-init``: best of N runs of the whole command (wall, incl. Python
start-up, imports, model loading and writing) and of the stage's own ``timings.total_s``.

    .venv/bin/python scripts/bench_fit_init.py [--views results/demo/views] [--model models/ict] [--runs 3]

Also prints the CPU time (user + sys) of the best run and the stage's timing breakdown. The
target (issue 6): under 2 s for 4 views on 2 cores. On a machine shared with other jobs,
compare CPU times as well as wall times.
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
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--albedo", default="", help="albedo model package (the workflow passes models/albedo)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")),
                    help="the hifihead executable to time")
    args = ap.parse_args()

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit-init"
        for _ in range(args.runs):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            extra = ["--albedo", args.albedo] if args.albedo else []
            p = subprocess.run([args.hifihead, "fit-init", args.views, "--out", str(out), "--model", args.model, *extra],
                               capture_output=True, text=True, env=os.environ.copy())
            wall = time.perf_counter() - t
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                sys.exit(f"fit-init failed ({p.returncode}):\n{p.stderr}")
            timings = json.loads((out / "fit-init.json").read_text())["timings"]
            cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            runs.append((wall, timings, cpu))
    best_wall = min(runs, key=lambda r: r[0])
    best_stage = min(runs, key=lambda r: r[1]["total_s"])
    print(f"fit-init {args.views}: best of {args.runs}")
    print(f"  wall (whole command) {best_wall[0]:.2f} s  (cpu {best_wall[2]:.2f} s)   all: "
          + ", ".join(f"{r[0]:.2f}" for r in runs))
    print(f"  stage total_s        {best_stage[1]['total_s']:.2f} s   all: "
          + ", ".join(f"{r[1]['total_s']:.2f}" for r in runs))
    print("  stage breakdown (best stage run): "
          + ", ".join(f"{k} {v:.2f}" for k, v in best_stage[1].items() if k != "total_s"))
    load = os.getloadavg()[0]
    print(f"  load average {load:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
