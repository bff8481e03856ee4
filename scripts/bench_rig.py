"""Benchmark ``hifihead rig``: best of N runs of the whole command (wall, incl. Python
start-up, imports, model loading and writing) and of the stage's own ``timings.total_s``.

    .venv/bin/python scripts/bench_rig.py [--head results/demo/head] [--model models/ict]
                                          [--method additive] [--runs 3]

Without --head (complete-head not run yet), a head folder is made as tests/test_rig.py makes
its fixture (a random identity of the model, tiny textures). Prints the CPU time (user +
sys) of the best run and the stage's breakdown. Target (issue 12): rig <= 2 s on 2 cores. On
a machine shared with other jobs, compare CPU times as well as wall times.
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

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        head = args.head or str(fixture_head(Path(tmp) / "head", args.model))
        out = Path(tmp) / "rig"
        for _ in range(args.runs):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            p = subprocess.run([args.hifihead, "rig", head, "--out", str(out), "--model", args.model,
                                "--method", args.method], capture_output=True, text=True, env=os.environ.copy())
            wall = time.perf_counter() - t
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                sys.exit(f"rig failed ({p.returncode}):\n{p.stderr}")
            timings = json.loads((out / "rig.json").read_text())["timings"]
            runs.append((wall, timings, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)))
    best = min(runs, key=lambda r: r[0])
    report = {"command": f"hifihead rig ({args.method}, {args.head or 'fixture head'})", "runs": args.runs,
              "wall_s": [round(r[0], 2) for r in runs], "best_wall_cpu_s": round(best[2], 2),
              "stage_total_s": [round(r[1]["total_s"], 2) for r in runs],
              "best_stage_breakdown_s": {k: round(v, 2) for k, v in min(runs, key=lambda r: r[1]["total_s"])[1].items()},
              "load_average": round(os.getloadavg()[0], 1), "cores": os.cpu_count()}
    print(json.dumps(report, indent=1))

if __name__ == "__main__":
    main()
