#!/usr/bin/env python
"""Benchmark: simulate a 240-frame selfie capture, end to end, with 1 and 2 render workers.

    .venv/bin/python scripts/bench_synth_capture.py [--model models/ict] [--subject DIR]

Without --subject it renders the model's mean identity with a plain texture (the cost does
not depend on the texture's content). Prints seconds per capture and per frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from hifihead.model import package
from hifihead.synth import scene, simulator, trajectory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    ap.add_argument("--subject", type=Path)
    ap.add_argument("--frames", type=int, default=240)
    args = ap.parse_args()
    model = package.load(args.model)
    if args.subject:
        head = scene.head_from_subject(args.subject, model)
    else:
        albedo = np.full((2048, 2048, 3), (0.55, 0.38, 0.3), np.float32)
        head = scene.head_from_model(model, model.mean, albedo, {}, (0.55, 0.38, 0.3), "population", "mean")
    cfg = dataclasses.replace(simulator.SimConfig(), protocol=trajectory.Protocol(n_frames=args.frames))
    print("| workers | frames | seconds | ms/frame |\n|---|---|---|---|")
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            simulator.write_capture(head, cfg, Path(tmp) / "cap", Path(tmp) / "truth", workers=workers)
            dt = time.perf_counter() - t
        print(f"| {workers} | {args.frames} | {dt:.1f} | {1e3 * dt / args.frames:.0f} |")


if __name__ == "__main__":
    main()
