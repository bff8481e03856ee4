"""Diagnostic: would optimize's poses be better with the vertex refinement's view corrections?

    python scripts/diag_view_corrections.py WORK FITS SUBJECT [SUBJECT ...]

WORK / FITS: an ``eval_fitting.py`` run's --work (views, truth) and --out (optimize fits). For
each subject the vertex refinement is re-run on optimize's identity and poses (as
``eval_vertex_refine.py`` does), and every non-front view's corrected pose, P' = P Tf^-1 D^-1
Tf (D: the refinement's rigid correction of the view's depth in the front camera, Tf the
front pose), is compared with optimize's P:

- against the truth: the error of the relative pose front -> view (rotation, and the
  displacement it gives the head's origin), each against the simulator's poses;
- self-consistency: the refined mesh ray-cast into the view with each pose against the view's
  own depth (median |difference| and signed mean over pixels within 3 mm, mm).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hifihead import artefacts
from hifihead.capture.camera import Intrinsics, rotation_matrix
from hifihead.fitting import settings as S
from hifihead.frames.rigid import rotation_angle_deg
from hifihead.model import package
from hifihead.render.raycast import raycast

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_vertex_refine import refine_one  # noqa: E402


def pose_error(M: np.ndarray, truth: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """(deg, mm) of relative pose M (4x4) against ``truth`` at ``point`` (3,) of the front camera."""
    E = M @ np.linalg.inv(truth)
    p = truth[:3, :3] @ point + truth[:3, 3]
    return rotation_angle_deg(E[:3, :3]), float(np.linalg.norm(E[:3, :3] @ p + E[:3, 3] - p) * 1e3)


def depth_gap(V: np.ndarray, triangles: np.ndarray, M: np.ndarray, depth: np.ndarray, K: Intrinsics) -> tuple[float, float]:
    """(median |gap|, signed mean gap) mm of the view's depth to the mesh V (front camera) moved by M."""
    r = raycast((V @ M[:3, :3].T + M[:3, 3]).astype(np.float32), triangles, K).depth.reshape(depth.shape)
    ok = (depth > 0) & np.isfinite(r)
    e = (depth - r)[ok] * 1e3
    e = e[np.abs(e) < 3.0]
    return float(np.median(np.abs(e))), float(e.mean())


def main() -> None:
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    work, fits, subjects = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
    model = package.load(Path("models/ict"))
    s = S.make({}, {})
    for name in subjects:
        opt = fits / name / "optimize"
        doc = json.loads((opt / "optimize.json").read_text())
        V, info, _ = refine_one(model, work / name / "views", opt, s)
        truth = json.loads((work / name / "truth" / "truth.json").read_text())
        up = np.eye(4)
        up[:3, :3] = rotation_matrix(int(truth["rotation_to_upright"]))
        T_true = {int(f["index"]): up @ np.asarray(f["model_to_camera"]).reshape(4, 4) for f in truth["frames"]}
        P = {u["group"]: np.asarray(u["model_to_camera"]).reshape(4, 4) for u in doc["views_used"]}
        frame = {u["group"]: int(u["frame"]) for u in doc["views_used"]}
        views = {v["group"]: v for v in json.loads((work / name / "views" / "views.json").read_text())["views"]}
        Tf = P["front"]
        for g, corr in info["view_corrections"].items():
            D = np.asarray(corr["front_camera"]).reshape(4, 4)
            M0 = P[g] @ np.linalg.inv(Tf)
            M1 = M0 @ np.linalg.inv(D)
            Mt = T_true[frame[g]] @ np.linalg.inv(T_true[frame["front"]])
            e0, e1 = pose_error(M0, Mt, Tf[:3, 3]), pose_error(M1, Mt, Tf[:3, 3])
            K = Intrinsics.from_json(views[g]["depth_intrinsics"])
            depth = artefacts.read_exr(work / name / "views" / views[g]["depth"])
            d0, d1 = (depth_gap(V, model.triangles, M, depth, K) for M in (M0, M1))
            print(f"{name} {g}: vs truth {e0[0]:.3f} deg {e0[1]:.3f} mm -> corrected {e1[0]:.3f} deg {e1[1]:.3f} mm; "
                  f"refined mesh vs the view's depth {d0[0]:.3f} ({d0[1]:+.3f}) -> {d1[0]:.3f} ({d1[1]:+.3f}) mm",
                  flush=True)


if __name__ == "__main__":
    main()
