"""Benchmark ``hifihead complete-head`` and ``hifihead head-textures``: best of N runs of each
whole command (wall, incl. Python start-up, imports, model loading and writing) and of the
stage's own ``timings.total_s``, with the CPU time (user + sys) of each.

    .venv/bin/python scripts/bench_complete_head.py [--views results/demo/views]
        [--optimize results/demo/optimize] [--maps results/demo/refine-maps]
        [--model models/ict] [--head-model models/head] [--runs 3]

Without --maps, a MAPS folder is made from optimize's albedo.exr upsampled to --maps-px with
flat normals, EXR and PNG as refine-maps writes them (refine-maps' maps have that size). The
target (issue 12): complete-head <= 1 s on 2 cores. On a machine shared with other jobs, compare CPU times as well as wall
times: the load average is printed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import benchlib

import cv2
import numpy as np

from hifihead import artefacts
from hifihead.color import srgb_encode


def make_maps(optimize: Path, out: Path, size: int) -> Path:
    albedo = cv2.resize(artefacts.read_exr(optimize / "albedo.exr")[..., :3], (size, size), interpolation=cv2.INTER_CUBIC)
    normal = np.zeros_like(albedo)
    normal[..., 2] = 1
    out.mkdir(parents=True, exist_ok=True)
    artefacts.write_exr(out / "albedo.exr", np.clip(albedo, 0, 1))
    artefacts.write_exr(out / "normal.exr", normal)
    # refine-maps writes full-size PNGs beside its EXRs (contract)
    artefacts.write_image(out / "albedo.png", np.round(srgb_encode(albedo) * 255).astype(np.uint8))
    artefacts.write_image(out / "normal.png", np.round((normal + 1) * 127.5).astype(np.uint8))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="results/demo/views")
    ap.add_argument("--optimize", default="results/demo/optimize")
    ap.add_argument("--maps", default="", help="refine-maps or regional-fit folder [default: made from optimize]")
    ap.add_argument("--maps-px", type=int, default=2048)
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--head-model", default="models/head")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")),
                    help="the hifihead executable to time")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        maps = Path(args.maps) if args.maps else make_maps(Path(args.optimize), Path(tmp) / "maps", args.maps_px)
        out, tex = Path(tmp) / "head", Path(tmp) / "head-textures"
        runs = benchlib.time_command([args.hifihead, "complete-head", args.views, args.optimize, "--out", out,
                                      "--model", args.model, "--head-model", args.head_model],
                                     out / "head.json", args.runs, "complete-head")
        tex_runs = benchlib.time_command([args.hifihead, "head-textures", out, maps, "--out", tex,
                                          "--model", args.model, "--head-model", args.head_model],
                                         tex / "textures.json", args.runs, "head-textures")
    benchlib.summary(f"complete-head {args.optimize}", runs)
    benchlib.summary(f"head-textures (maps {maps.name if args.maps else f'{args.maps_px} px'})", tex_runs)


if __name__ == "__main__":
    main()
