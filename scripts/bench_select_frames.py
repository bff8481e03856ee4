#!/usr/bin/env python
"""Benchmark ``hifihead select-frames`` end to end on a simulated 240-frame 640x480 capture.

Simulates the capture once (kept in --work, reused by later runs), then runs the stage as a
separate process pinned to 2 CPU cores, REPEAT times, and prints a table of the stage's own
timings (report.json: landmarks, screening, depth, selection, output, total) and the wall time
of the whole command (process start, imports and writing included), with the machine's load
average before each run, since other work on the machine slows every number down.

Usage: python scripts/bench_select_frames.py --model models/ict [--work /tmp/bench-select]
       [--frames 240] [--repeat 3] [--landscape]
The target (issue: select-frames): total at most 10 s on 2 cores, landmark detection included.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

COLUMNS = ("landmarks", "screening", "depth", "selection", "output", "total")


def simulate(model_dir: Path, work: Path, frames: int, landscape: bool) -> Path:
    from hifihead.frames.simulated import sim_head
    from hifihead.model import package
    from hifihead.synth import simulator, trajectory

    cap = work / f"capture-{frames}{'-landscape' if landscape else ''}"
    if (cap / "capture.json").is_file():
        return cap
    model = package.load(model_dir)
    head = sim_head(model, model_dir, 7, work)
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=frames), landscape=landscape, seed=7)
    t = time.perf_counter()
    simulator.write_capture(head, cfg, cap, work / f"truth-{cap.name}", workers=2)
    print(f"simulated {frames} frames in {time.perf_counter() - t:.0f} s -> {cap}", file=sys.stderr)
    return cap


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-select-frames"))
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--landscape", action="store_true", help="store the frames rotated, as a TrueDepth video")
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    cap = simulate(args.model, args.work, args.frames, args.landscape)
    hifihead = shutil.which("hifihead") or str(Path(sys.executable).with_name("hifihead"))
    cores = sorted(os.sched_getaffinity(0))[: args.cores] if hasattr(os, "sched_getaffinity") else None
    rows = []
    for r in range(args.repeat):
        out = args.work / "views"
        load = os.getloadavg()[0]
        t = time.perf_counter()
        proc = subprocess.run([hifihead, "select-frames", str(cap), "--out", str(out), "--model", str(args.model),
                               "--workers", str(args.cores)], capture_output=True, text=True,
                              preexec_fn=(lambda: os.sched_setaffinity(0, cores)) if cores else None)
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            print(proc.stdout + proc.stderr, file=sys.stderr)
            return proc.returncode
        rep = json.loads((out / "report.json").read_text())
        rows.append({**{k: rep["timings_s"][k] for k in COLUMNS}, "wall": wall, "load": load,
                     "groups": ",".join(rep["groups_found"])})
    print(f"select-frames on {cap} ({args.frames} frames, {rep['detector']['name']}, "
          f"{args.cores} cores: {cores}, {os.cpu_count()} on the machine)")
    head = f"{'run':>3} {'load1':>6} " + " ".join(f"{c:>10}" for c in COLUMNS) + f" {'wall':>8}  groups"
    print(head)
    print("-" * len(head))
    for k, row in enumerate(rows):
        print(f"{k + 1:>3} {row['load']:6.2f} " + " ".join(f"{row[c]:10.2f}" for c in COLUMNS)
              + f" {row['wall']:8.2f}  {row['groups']}")
    best = min(rows, key=lambda x: x["wall"])
    print(f"best: stage total {best['total']:.2f} s, wall {best['wall']:.2f} s (target <= 10 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
