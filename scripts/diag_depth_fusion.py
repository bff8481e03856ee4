"""Diagnostic: temporal depth fusion's settings against the exact depth of a simulated capture.

    python scripts/diag_depth_fusion.py VIEWS CAPTURE TRUTH [--frames 1 2 3] [--gate-mm 1 1.5 2.5]

VIEWS: a select-frames folder made WITHOUT fusion (``--settings-json '{"fusion": {"frames": 0}}'``)
of the capture folder CAPTURE (ingested); TRUTH: its truth folder. For every selected view and
every combination of settings, the view's depth is fused with its neighbours (loaded and
preprocessed as select-frames does) and compared with the truth mesh ray-cast at the view's
true pose over the face (``diag_clean_depth.measure``'s statistics), with the CPU seconds the
fusion took.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np

from hifihead import artefacts
from hifihead.capture.camera import Intrinsics
from hifihead.capture.folder import Capture
from hifihead.frames import fusion
from hifihead.frames import landmarks as L
from hifihead.frames.depth import preprocess, register_to_color
from hifihead.frames.selection import face_mask
from hifihead.frames.settings import Settings
from hifihead.model import package

from diag_clean_depth import exact_depth


def face_hull(points2d: list, K: Intrinsics, cK: Intrinsics, shape) -> np.ndarray:
    p = np.array([q for q in points2d if q is not None], np.float64)
    p = (p + 0.5) * (K.width / cK.width) - 0.5
    m = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(m, cv2.convexHull(np.round(p).astype(np.int32)), 1)
    return m > 0


def stats(d: np.ndarray, gt: np.ndarray, face: np.ndarray) -> tuple[float, float, float]:
    both = (d > 0) & (gt > 0) & face
    e = np.abs(d - gt)[both] * 1e3
    e = e[e < 5.0]
    return float(np.median(e)), float(np.percentile(e, 90)), float(np.sqrt(np.mean(e ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("views", type=Path)
    ap.add_argument("capture", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--gate-mm", type=float, nargs="+", default=[1.0, 1.5, 2.5])
    ap.add_argument("--model", type=Path, default=Path("models/ict"))
    a = ap.parse_args()
    doc = artefacts.read_json(a.views / "views.json")
    truth = artefacts.read_json(a.truth / "truth.json")
    cap = Capture(a.capture)
    model = package.load(a.model)
    scheme = L.scheme_for(doc["landmark_scheme"], model)
    base = Settings()
    rot = cap.rotation_to_upright
    d2c = cap.manifest["depth"]["registration"].get("depth_to_color")
    d2c = None if d2c is None else np.asarray(d2c).reshape(4, 4)
    cache: dict[int, np.ndarray] = {}

    def load(i: int) -> np.ndarray:
        if i not in cache:
            d, _ = register_to_color(cap.depth(i), cap.depth_intrinsics(i), cap.color_intrinsics(i), rot, d2c)
            cache[i] = preprocess(d, base.depth)
        return cache[i]

    for v in doc["views"]:
        depth = artefacts.read_exr(a.views / v["depth"])
        K, cK = Intrinsics.from_json(v["depth_intrinsics"]), Intrinsics.from_json(v["color_intrinsics"])
        gt = exact_depth(a.truth, truth, int(v["frame"]), K, depth.shape)
        pts = np.array([q if q is not None else [np.nan, np.nan] for q in v["landmarks"]["points2d"]])
        face = face_hull(v["landmarks"]["points2d"], K, cK, depth.shape)
        mask = face_mask(scheme, pts, K, cK)
        print(f"{v['group']} (frame {v['frame']}): single frame median/p90/rms "
              + " / ".join(f"{x:.3f}" for x in stats(depth, gt, face)) + " mm")
        for k in a.frames:
            others = [(i, load(i)) for i in fusion.neighbour_indices(int(v["frame"]), len(cap), k)]
            for g in a.gate_mm:
                s = dataclasses.replace(base.fusion, frames=k, gate_m=g * 1e-3)
                t = time.process_time()
                fused, rep = fusion.fuse_depth(depth, K, mask, others, s)
                cpu = time.process_time() - t
                print(f"  frames +-{k} gate {g} mm: " + " / ".join(f"{x:.3f}" for x in stats(fused, gt, face))
                      + f" mm; {rep['frames_used']} frames, {rep['samples_per_pixel']:.2f} samples/px, {cpu:.2f} CPU s")


if __name__ == "__main__":
    main()
