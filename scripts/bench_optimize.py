"""Benchmark of `hifihead optimize`: total time and the per-iteration breakdown.

    python scripts/bench_optimize.py [VIEWS INIT] [--set KEY=VALUE ...] [--albedo DIR]

Defaults: the demo's select-frames and fit-init folders (results/demo/views,
results/demo/fit-init), the default settings (4 views, 300x300 crops, identity loss on).
Prints wall and CPU seconds per phase and per iteration: visibility (numba z-buffer),
forward (torch render + losses), backward, identity (SFace on the front view, every k-th
step), refresh (contour re-match), step (Adam), refine (the depth refinement after the loop,
once: its ms/it column is not per step; with the default geometry-first schedule it is the
Gauss-Newton geometry, and solve the albedo/light IRLS, both once). CPU time is the process's (all threads): on
a shared machine whose load average exceeds its cores, wall time mostly measures the
neighbours. The target (issue 6): optimize under 30 s on 2 cores, identity loss included.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("views", nargs="?", type=Path, default=REPO / "results/demo/views")
    ap.add_argument("init", nargs="?", type=Path, default=REPO / "results/demo/fit-init")
    ap.add_argument("--model", type=Path, default=REPO / "models/ict")
    ap.add_argument("--albedo", type=Path, default=None)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args()

    from hifihead.fitting import optimize as O
    from hifihead.fitting import settings as S
    from hifihead.malloc import keep_large_blocks

    keep_large_blocks()             # as the stage's command does

    s = S.make({}, S.parse_overrides(a.sets))
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        doc = O.run(a.views, a.init, Path(tmp) / "optimize", a.model, a.albedo, s)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    t = doc["timings"]
    n = max(1, int(t["iterations"]))
    gf = s.geometry_first
    every = gf.identity_every if gf.enabled else s.identity_every
    print(f"views: {[v['group'] for v in doc['views_used']]}  crop {s.crop_size}  "
          f"schedule {'geometry first' if gf.enabled else 'joint'}  Adam steps {n}  "
          f"threads {s.threads}  identity weight {s.weights.identity} every {every}")
    print(f"load average: {load0:.1f} at start, {os.getloadavg()[0]:.1f} at end ({os.cpu_count()} CPUs)")
    print(f"{'phase':<12}{'wall s':>9}{'cpu s':>9}{'wall ms/it':>12}{'cpu ms/it':>11}")
    for k in ("visibility", "forward", "backward", "identity", "refresh", "step", "refine", "solve", "loop"):
        w, c = t.get(f"{k}_s", 0.0), t.get(f"{k}_cpu_s", 0.0)
        print(f"{k:<12}{w:9.2f}{c:9.2f}{1e3 * w / n:12.1f}{1e3 * c / n:11.1f}")
    print(f"setup {t['setup_s']:.2f} s (wall), identity network setup {t.get('identity_setup_s', 0):.2f} s")
    print(f"optimize total: {wall:.2f} s wall, {cpu:.2f} s CPU (incl. writing outputs)")
    print(f"final losses: { {k: (None if v is None else round(v, 4)) for k, v in doc['final_losses'].items()} }")
    print(f"identity cosine: {doc['identity_cosine']}")
    if doc.get("refine"):
        r = doc["refine"]
        print(f"refine: {r['iterations']} Gauss-Newton iterations, {r['depth_samples']} depth samples, "
              f"correction {r['correction_deg']:.2f} deg / {r['correction_mm']:.2f} mm")


if __name__ == "__main__":
    sys.exit(main())
