#!/usr/bin/env python
"""Acceptance check of select-frames on a simulated capture with ground truth.

    .venv/bin/python scripts/eval_select_frames.py VIEWS_DIR TRUTH_DIR

Prints, per selected view, the true yaw/pitch and whether it lies in the group's window,
the simulator's flags for that frame, and the relative-pose error to the front view
(rotation in degrees, and the displacement in mm it gives the face centre, i.e. the head's
origin in the front camera) against the ground truth. Passes when every view is inside its
window and unflagged, with rotation error < MAX_ROT_DEG and displacement < MAX_FACE_MM.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from hifihead import artefacts
from hifihead.capture.camera import rotation_matrix
from hifihead.frames import rigid
from hifihead.frames.settings import Settings

MAX_ROT_DEG = 2.0
MAX_FACE_MM = 5.0


def main(views_dir: Path, truth_dir: Path) -> int:
    views = artefacts.read_json(views_dir / "views.json", "hifihead.views/1")
    truth = artefacts.read_json(truth_dir / "truth.json", "hifihead.capture-truth/1")
    groups = {g.name: g for g in Settings().groups}
    frames = {f["index"]: f for f in truth["frames"]}
    P = np.eye(4)
    P[:3, :3] = rotation_matrix(truth["rotation_to_upright"])
    T = {i: P @ np.array(f["model_to_camera"]).reshape(4, 4) for i, f in frames.items()}
    front = views["views"][0]
    ok = True
    print(f"groups found {views['groups_found']}, missing {views['groups_missing']}")
    print(f"pass: every view inside its window, unflagged, rotation error < {MAX_ROT_DEG} deg and "
          f"displacement at the face < {MAX_FACE_MM} mm")
    print("| group | frame | true yaw | true pitch | in window | blurred/eyes closed/mouth open | rot err deg | at face mm |")
    print("|---|---|---|---|---|---|---|---|")
    for v in views["views"]:
        t = frames[v["frame"]]
        inside = groups[v["group"]].contains(t["yaw_deg"], t["pitch_deg"])
        flags = "/".join("yes" if t[k] else "no" for k in ("blurred", "eyes_closed", "mouth_open"))
        gt = T[v["frame"]] @ np.linalg.inv(T[front["frame"]])
        est = np.array(v["front_to_view"]).reshape(4, 4)
        rot = rigid.rotation_angle_deg(est[:3, :3] @ gt[:3, :3].T)
        # displacement the pose error gives the head's origin (the face centre) in the front camera
        centre = T[front["frame"]][:3, 3]
        trans = 1e3 * np.linalg.norm((est[:3, :3] - gt[:3, :3]) @ centre + est[:3, 3] - gt[:3, 3])
        ok &= inside and flags == "no/no/no" and rot < MAX_ROT_DEG and trans < MAX_FACE_MM
        print(f"| {v['group']} | {v['frame']} | {t['yaw_deg']:+.1f} | {t['pitch_deg']:+.1f} | {inside} | {flags} | {rot:.2f} | {trans:.2f} |")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
