"""Benchmark ``hifihead export`` on a full-size rig: the ICT model (26,719 vertices, its
expressions as the 52 ARKit targets) with 2048-pixel albedo and normal maps for the face and
scalp tiles (512 for the others). Best of N runs of the whole command (wall, incl. Python
start-up and imports) and of the stage's own ``timings.total_s``; the GLB's size split into
images and geometry + morph targets.

    .venv/bin/python scripts/bench_export.py [--model models/ict] [--runs 3] [--albedo results/demo/optimize/albedo.png]
                                             [--screenshots docs/images]

The target (issue 12): export <= 3 s on 2 cores. With --screenshots, the viewer is also
opened in headless Chromium and shot at neutral, jawOpen, eyeBlinkLeft and mouthSmileLeft
(DIR/export_<name>.png; JPEG-like sizes stay small because the page is 800x600).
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

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))


def full_size_rig(model: Path, root: Path, albedo: Path | None) -> None:
    """The tests' ICT rig fixture with 2048 maps for tiles 0 and 1 (smooth content, so the
    PNGs compress like real maps rather than like noise)."""
    from test_export import make_ict_rig, textures_of

    from hifihead import artefacts

    make_ict_rig(model, root, size=512)
    tex = textures_of(root) / "textures"
    hi = 2048
    if albedo is not None and albedo.is_file():
        a = cv2.resize(artefacts.read_image(albedo)[:, :, :3], (hi, hi), interpolation=cv2.INTER_CUBIC)
    else:
        y, x = np.mgrid[0:hi, 0:hi] / hi
        a = np.stack([200 + 20 * np.sin(9 * x), 150 + 15 * np.sin(7 * y), 125 + 10 * np.sin(5 * x * y)], -1)
    artefacts.write_image(tex / "skin_albedo.png", np.clip(a, 0, 255).astype(np.uint8))
    scalp = cv2.resize(artefacts.read_image(tex / "scalp_albedo.png"), (hi, hi), interpolation=cv2.INTER_CUBIC)
    artefacts.write_image(tex / "scalp_albedo.png", scalp)
    y, x = (np.mgrid[0:hi, 0:hi] + 0.5) / hi
    n = np.stack([0.15 * np.sin(40 * x) * np.cos(30 * y), 0.15 * np.cos(35 * y), np.ones_like(x)], -1)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    for t in (0, 1):
        artefacts.write_image(tex / f"tile{t}_normal.png", np.round((n + 1) / 2 * 255).astype(np.uint8))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="models/ict")
    ap.add_argument("--albedo", default="results/demo/optimize/albedo.png",
                    help="a tile-0 albedo PNG to upscale for the face map (synthetic when absent)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--screenshots", type=Path, default=None, help="folder for the viewer screenshots")
    ap.add_argument("--hifihead", default=str(Path(sys.executable).with_name("hifihead")))
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        rig, out = Path(tmp) / "rig", Path(tmp) / "export"
        full_size_rig(Path(args.model), rig, Path(args.albedo))
        runs = []
        for _ in range(args.runs):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            p = subprocess.run([args.hifihead, "export", str(rig), "--textures", str(rig.parent / "head-textures"),
                                "--out", str(out)], capture_output=True, text=True,
                               env=os.environ.copy())
            wall = time.perf_counter() - t
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if p.returncode != 0:
                sys.exit(f"export failed ({p.returncode}):\n{p.stderr}")
            doc = json.loads((out / "head.json").read_text())
            runs.append((wall, doc["timings"], (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)))
        walls, stage = [r[0] for r in runs], [r[1]["total_s"] for r in runs]
        fastest, quickest_stage = runs[int(np.argmin(walls))], runs[int(np.argmin(stage))][1]
        g = doc["glb"]
        print(f"export of the full-size ICT rig (26,719 vertices, 52 targets, 2048 maps), {args.runs} runs:")
        print(f"  whole command: best {min(walls):.2f} s wall, {fastest[2]:.2f} s cpu; runs {np.round(walls, 2).tolist()}")
        print(f"  stage total_s: best {min(stage):.2f} s; runs {np.round(stage, 2).tolist()}; best run: "
              + ", ".join(f"{k} {v:.2f}" for k, v in quickest_stage.items() if k != "total_s"))
        print(f"  head.glb {g['bytes'] / 1e6:.1f} MB: images {g['bytes_images'] / 1e6:.1f} MB, "
              f"geometry + morph targets {(g['bytes'] - g['bytes_images']) / 1e6:.1f} MB; "
              f"head.obj {(out / 'head.obj').stat().st_size / 1e6:.1f} MB")
        for m in doc["meshes"]:
            print(f"    {m['name']:14s} {m['vertices']:6d} vertices {m['triangles']:6d} triangles "
                  f"{m['morph_offsets_stored']:7d} morph offsets stored")
        print(f"  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        if args.screenshots is not None:
            from hifihead.export import web

            shots = [{"name": "export_neutral", "weights": {}},
                     {"name": "export_jawOpen", "weights": {"jawOpen": 1}},
                     {"name": "export_eyeBlinkLeft", "weights": {"jawOpen": 0, "eyeBlinkLeft": 1}},
                     {"name": "export_mouthSmileLeft", "weights": {"eyeBlinkLeft": 0, "mouthSmileLeft": 1}}]
            r = web.screenshots(out, shots, args.screenshots, (800, 600))
            for s in shots:
                f = args.screenshots / f"{s['name']}.png"
                print(f"  {f} {f.stat().st_size / 1e3:.0f} kB")
            errors = [m for m in r["console"] if m["type"] in ("error", "pageerror")]
            print(f"  console errors: {errors or 'none'}")


if __name__ == "__main__":
    main()
