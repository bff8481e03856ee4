"""Selection: the sharpest front frame, then per other group the sharpest frame that moved
rigidly with respect to it (blur scores within ``sharpness_tolerance`` of the sharpest count
as equally sharp; among those the frame nearest the group's centre pose wins).

- Sharpness (motion-blur score): variance of the Laplacian-of-Gaussian response of the face
  crop (landmark box plus 10 %), resampled to a fixed width so that the score does not depend
  on how large the face is in the image. Larger is sharper.
- Rigidity: the frame's rigid landmarks (``Scheme.rigid``) are lifted to 3D with its depth
  and so are the front frame's; a landmark is used only when it is visible in both views
  (its mean-face surface normal, turned by the frame's rough pose, faces the camera by at
  least ``visibility_min_cos``: in a left view the subject's left cheek drops out, in an up
  view the points under the chin would). RANSAC over Umeyama / Arun fits gives the motion
  front -> view; a frame whose consensus set is under ``min_inliers`` points or
  ``min_inlier_fraction`` of the used landmarks, or (video) more than ``max_inlier_drop``
  below the median fraction of its group's candidates, has changed shape (expression) and
  is rejected (``non_rigid``).
- Pose via the front: the frame's rotation is also known as the front frame's rough pose
  composed with the rigid motion, which is free of the mean-face bias of the frame's own
  PnP pose (several degrees at 40 degrees of yaw); outside the group's window (video: by
  ``refined_window_margin_deg``) the frame is rejected (``outside_window``).
- Jaw (video): the 3D distance from the chin to the nose bridge (lifted landmarks) above
  ``jaw_relative_max`` x the group's median marks an open mouth that the 2D ratio missed
  (``mouth_open``): an open jaw moves the chin down by a centimetre or more.
- The chosen view's motion is then refined by point-to-plane ICP between the two depth maps'
  rigid face regions (inside the face outline, without the mouth, chin and jaw below the
  nose), starting from the RANSAC motion; the refinement is kept when the surfaces fit
  closely (over 30 % of the front points matched, RMS point-to-plane distance under 1.5 mm)
  and it stays within 15 degrees and 3 cm of the RANSAC motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..capture.camera import Intrinsics
from . import rigid
from .depth import normals, point_cloud
from .landmarks import Scheme
from .screening import FrameInfo
from .settings import Selection


def sharpness(image: np.ndarray, box: tuple[float, float, float, float], s: Selection) -> float:
    """LoG variance of the face crop (RGB or grey image, landmark box in its pixels)."""
    x0, y0, x1, y1 = box
    mx, my = 0.1 * (x1 - x0), 0.1 * (y1 - y0)
    h, w = image.shape[:2]
    a, b = int(max(0, np.floor(x0 - mx))), int(min(w, np.ceil(x1 + mx)))
    c, d = int(max(0, np.floor(y0 - my))), int(min(h, np.ceil(y1 + my)))
    if b - a < 8 or d - c < 8:
        return 0.0
    crop = image[c:d, a:b]
    if crop.ndim == 3:
        crop = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
    width = s.blur_crop_px
    height = max(8, round(width * (d - c) / (b - a)))
    crop = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    log = cv2.Laplacian(cv2.GaussianBlur(crop, (0, 0), s.blur_sigma_px), cv2.CV_32F, ksize=3)
    return float(log.var() * 1e4)


@dataclass
class View:
    """A kept frame with what selection needs: upright colour intrinsics, preprocessed depth
    registered to colour (with its intrinsics; None until the frame is chosen: a candidate
    needs only its landmarks' depth) and the lifted landmarks (N, 3), NaN = none."""

    frame: FrameInfo
    color_K: Intrinsics
    depth: np.ndarray | None
    depth_K: Intrinsics
    points3d: np.ndarray
    fit: rigid.RigidFit | None = None
    used: np.ndarray | None = None
    icp: dict = field(default_factory=dict)
    fusion: dict | None = None        # temporal depth fusion's report (fusion.fuse_view), None: not fused


def visible(scheme: Scheme, normals: np.ndarray, frame: FrameInfo, min_cos: float) -> np.ndarray:
    """(N,) bool: the landmark's surface faces the camera (rough pose, mean-face normals)."""
    R, t = frame.pose.R, frame.pose.t
    X = scheme.to_model @ R.T + t
    n = normals @ R.T
    cos = -(n * X).sum(axis=1) / np.maximum(np.linalg.norm(X, axis=1), 1e-9)
    return cos > min_cos


def rigidity(front: View, view: View, scheme: Scheme, normals: np.ndarray, s: Selection) -> tuple[rigid.RigidFit | None, np.ndarray]:
    """RANSAC rigid motion front -> view on the rigid landmarks visible and lifted in both."""
    use = (scheme.rigid & visible(scheme, normals, front.frame, s.visibility_min_cos)
           & visible(scheme, normals, view.frame, s.visibility_min_cos)
           & np.isfinite(front.points3d).all(axis=1) & np.isfinite(view.points3d).all(axis=1))
    if use.sum() < s.min_landmarks_3d:
        return None, use
    fit = rigid.ransac_rigid(front.points3d[use], view.points3d[use], s.ransac_threshold_m,
                             s.ransac_iterations, s.ransac_sample, np.random.default_rng(s.seed))
    return fit, use


def face_mask(scheme: Scheme, points2d: np.ndarray, K: Intrinsics, color_K: Intrinsics) -> np.ndarray:
    """(H, W) bool mask on the depth grid K of the face's rigid part: inside the face outline,
    without the lower face (the convex hull of the mouth, the chin and the outline points below
    the nose), which an open jaw or a smile moves."""
    sx, sy = K.width / color_K.width, K.height / color_K.height
    p = np.asarray(points2d, np.float64)
    p = np.stack([(p[:, 0] + 0.5) * sx - 0.5, (p[:, 1] + 0.5) * sy - 0.5], axis=1)
    m = np.zeros((K.height, K.width), np.uint8)
    cv2.fillPoly(m, [np.round(p[scheme.outline]).astype(np.int32)], 1)
    if scheme.mouth:
        # lower face: outline points lower (on the mean face) than the nose's base
        y_nose = scheme.to_model[scheme.lower_face_top, 1]
        lower = [k for k in scheme.outline if scheme.to_model[k, 1] < y_nose]
        hull = cv2.convexHull(np.round(p[lower + scheme.mouth]).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 0)
    return m > 0


def refine(front: View, view: View, scheme: Scheme, s: Selection) -> dict:
    """ICP refinement of view.fit (front -> view). Returns the report entry; sets
    ``view.icp['matrix']`` when the refinement is accepted."""
    init = view.fit.matrix
    fm = face_mask(scheme, front.frame.landmarks.points, front.depth_K, front.color_K)
    vm = face_mask(scheme, view.frame.landmarks.points, view.depth_K, view.color_K)
    nv = normals(view.depth, view.depth_K)
    vm &= np.abs(nv).sum(axis=-1) > 0
    step = max(1, int(round(np.sqrt(fm.sum() / 3000))))     # ~3000 source points
    src = point_cloud(front.depth, front.depth_K, fm, step=step)
    dst = point_cloud(view.depth, view.depth_K, vm)
    if len(src) < 200 or len(dst) < 200:
        return {"accepted": False, "why": "too few face depth points"}
    T, fitness, rmse = rigid.icp_refine(src, dst, nv[vm], init, s.icp_max_distance_m)
    dR = rigid.rotation_angle_deg(T[:3, :3] @ init[:3, :3].T)
    c = src.mean(axis=0)
    dt = float(np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (init[:3, :3] @ c + init[:3, 3])))
    # trust the depth over the landmarks (which slide on a turned face: RANSAC on them can be a
    # few degrees off at 40 degrees of yaw) when the surfaces fit closely
    ok = fitness > 0.3 and rmse < 0.0015 and dR < 15.0 and dt < 0.03
    out = {"accepted": bool(ok), "fitness": round(fitness, 4), "rmse_mm": round(rmse * 1e3, 3),
           "change_deg": round(dR, 3), "change_mm": round(dt * 1e3, 3), "points": [len(src), len(dst)]}
    if ok:
        view.icp["matrix"] = T
    return out
