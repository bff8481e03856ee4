"""Diagnostic: replace a simulated capture's selected-view depth by the exact depth of its
ground-truth head, so that an optimize run on it separates sensor/preprocessing error from
what the optimiser itself leaves (issue 6: the fit sits at ~1.9 x the basis oracle).

    python scripts/diag_clean_depth.py VIEWS TRUTH --out CLEAN_VIEWS
    python scripts/diag_clean_depth.py VIEWS TRUTH --measure [--json NOISE.json]

VIEWS: a select-frames folder of a simulated capture; TRUTH: its truth folder. CLEAN_VIEWS
is a copy of VIEWS whose depth.exr files hold the truth mesh ray-cast at each view's true
pose (upright camera, the view's depth intrinsics; 0 off the head). ``--measure`` writes
nothing but the comparison: per view the error of its depth against the exact depth where
both are valid, and over the face (the landmarks' convex hull) its median, p90 and RMS (of
errors under 5 mm: silhouettes left out), in mm.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from hifihead import artefacts
from hifihead.capture.camera import Intrinsics, rotation_matrix
from hifihead.render.raycast import raycast


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("views", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--measure", action="store_true", help="only compare the views' depth with the exact depth")
    ap.add_argument("--json", type=Path, help="with --measure: also write the numbers here")
    a = ap.parse_args()
    if a.measure:
        measure(a.views, a.truth, a.json)
        return
    if a.out is None:
        ap.error("--out is required (or --measure)")
    truth = artefacts.read_json(a.truth / "truth.json")
    mesh = artefacts.read_ply(a.truth / truth["mesh"])
    frames = {int(f["index"]): np.asarray(f["model_to_camera"], np.float64).reshape(4, 4) for f in truth["frames"]}
    up = np.eye(4)
    up[:3, :3] = rotation_matrix(int(truth["rotation_to_upright"]))
    if a.out.exists():
        shutil.rmtree(a.out)
    shutil.copytree(a.views, a.out)
    doc = artefacts.read_json(a.out / "views.json")
    for v in doc["views"]:
        T = up @ frames[int(v["frame"])]
        V = mesh["vertices"].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        K = Intrinsics.from_json(v["depth_intrinsics"])
        frags = raycast(V.astype(np.float32), mesh["faces"], K)
        old = artefacts.read_exr(a.out / v["depth"])
        artefacts.write_exr(a.out / v["depth"], frags.depth.reshape(old.shape).astype(np.float32))
        both = (old.reshape(frags.depth.shape) > 0) & (frags.depth > 0)
        diff = np.abs(old.reshape(frags.depth.shape) - frags.depth)[both] * 1000
        print(f"{v['group']}: sensor vs truth depth where both valid: median {np.median(diff):.2f} mm, "
              f"p90 {np.percentile(diff, 90):.2f} mm over {both.sum()} px")


def exact_depth(truth_dir: Path, truth: dict, frame: int, K: Intrinsics, shape) -> np.ndarray:
    """The truth mesh ray-cast at frame ``frame``'s true pose (upright camera, intrinsics K)."""
    mesh = artefacts.read_ply(truth_dir / truth["mesh"])
    T_frame = next(np.asarray(f["model_to_camera"], np.float64).reshape(4, 4) for f in truth["frames"]
                   if int(f["index"]) == frame)
    up = np.eye(4)
    up[:3, :3] = rotation_matrix(int(truth["rotation_to_upright"]))
    T = up @ T_frame
    V = mesh["vertices"].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return raycast(V.astype(np.float32), mesh["faces"], K).depth.reshape(shape)


def measure(views: Path, truth_dir: Path, out: Path | None) -> None:
    import cv2
    truth = artefacts.read_json(truth_dir / "truth.json")
    doc = artefacts.read_json(views / "views.json")
    res = {}
    for v in doc["views"]:
        d = artefacts.read_exr(views / v["depth"])
        K = Intrinsics.from_json(v["depth_intrinsics"])
        cK = Intrinsics.from_json(v["color_intrinsics"])
        gt = exact_depth(truth_dir, truth, int(v["frame"]), K, d.shape)
        p = np.array([q for q in v["landmarks"]["points2d"] if q is not None], np.float64)
        p = (p + 0.5) * (K.width / cK.width) - 0.5
        face = np.zeros(d.shape, np.uint8)
        cv2.fillConvexPoly(face, cv2.convexHull(np.round(p).astype(np.int32)), 1)
        both = (d > 0) & (gt > 0) & (face > 0)
        e = np.abs(d - gt)[both] * 1e3
        e = e[e < 5.0]
        fus = v.get("depth_fusion") or {}
        res[v["group"]] = {"median_mm": float(np.median(e)), "p90_mm": float(np.percentile(e, 90)),
                           "rms_mm": float(np.sqrt(np.mean(e ** 2))), "pixels": int(len(e)),
                           "frames_used": fus.get("frames_used", 1)}
        r = res[v["group"]]
        print(f"{v['group']}: face depth vs exact: median {r['median_mm']:.3f} p90 {r['p90_mm']:.3f} "
              f"rms {r['rms_mm']:.3f} mm over {r['pixels']} px ({r['frames_used']} frames)")
    if out is not None:
        out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
