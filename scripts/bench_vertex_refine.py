#!/usr/bin/env python
"""Speed of optimize's vertex refinement (fitting/vertex_refine.py) on the demo capture.

    python scripts/bench_vertex_refine.py [--views results/demo/views] [--optimize results/demo/optimize] [--runs 5]
        [--set KEY=VALUE ...]     # a vertex_refine setting other than the default (e.g. reverse_weight=0.25)

Runs the refinement (fused depth + solve) on a finished optimize fit N times in this process
(the model and the imports loaded once, as inside optimize) and prints the median and best
wall and CPU seconds, the split and the load average. Target: < 2 s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=Path, default=REPO / "results/demo/views")
    ap.add_argument("--optimize", type=Path, default=REPO / "results/demo/optimize")
    ap.add_argument("--model", type=Path, default=REPO / "models/ict")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="vertex_refine setting")
    a = ap.parse_args()
    from hifihead.fitting import settings as S
    from hifihead.fitting import vertex_refine as VR
    from hifihead.model import package

    model = package.load(a.model)
    doc = json.loads((a.optimize / "optimize.json").read_text())
    used = {v["group"]: v for v in json.loads((a.views / "views.json").read_text())["views"]}
    entries = [used[u["group"]] for u in doc["views_used"]]
    poses = np.stack([np.asarray(u["model_to_camera"], np.float64).reshape(4, 4) for u in doc["views_used"]])
    front = [u["group"] for u in doc["views_used"]].index(doc["reference"]["group"])
    ident = np.asarray(doc["shape"]["identity"], np.float64)
    s = S.make({}, S.parse_overrides([f"vertex_refine.{x}" for x in a.set]))
    runs = []
    for _ in range(a.runs):
        t, c = time.perf_counter(), time.process_time()
        r = VR.refine(model, a.views, entries, poses, front, ident, [float("nan")] * len(entries), s.vertex_refine,
                      s.depth_noise_reference_mm)
        runs.append((time.perf_counter() - t, time.process_time() - c, r.info["timings"]))
    wall, cpu = [x[0] for x in runs], [x[1] for x in runs]
    best = min(runs, key=lambda x: x[0])
    print(f"vertex refinement, {a.runs} runs, {r.info['depth_samples']} depth samples, {r.info['vertices']} vertices: "
          f"wall median {statistics.median(wall):.2f} s (best {min(wall):.2f}), CPU median {statistics.median(cpu):.2f} s "
          f"(best {min(cpu):.2f}); best run: fused depth {best[2]['fused_depth_s']:.2f} s, solve {best[2]['solve_s']:.2f} s; "
          f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
