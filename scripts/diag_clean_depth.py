"""Diagnostic: replace a simulated capture's selected-view depth by the exact depth of its
ground-truth head, so that an optimize run on it separates sensor/preprocessing error from
what the optimiser itself leaves (issue 6: the fit sits at ~1.9 x the basis oracle).

    python scripts/diag_clean_depth.py VIEWS TRUTH --out CLEAN_VIEWS

VIEWS: a select-frames folder of a simulated capture; TRUTH: its truth folder. CLEAN_VIEWS
is a copy of VIEWS whose depth.exr files hold the truth mesh ray-cast at each view's true
pose (upright camera, the view's depth intrinsics; 0 off the head).
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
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


if __name__ == "__main__":
    main()
