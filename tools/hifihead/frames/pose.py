"""Rough head pose from 2D landmarks: PnP (EPnP + Levenberg-Marquardt refinement) against the
corresponding points of the model's mean face.

Poses are model -> camera transforms of the upright image's camera (OpenCV axes); angles
follow the ground-truth convention (``synth.trajectory``): yaw > 0 turns the subject to their
left, pitch > 0 lifts the chin, roll about the face's forward axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..capture.camera import Intrinsics
from ..synth.trajectory import angles_from_rotation


@dataclass
class RoughPose:
    ok: bool
    R: np.ndarray            # (3, 3) model -> camera
    t: np.ndarray            # (3,) metres
    yaw: float
    pitch: float
    roll: float
    residual_px: float       # median reprojection error of the points used

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def to_json(self) -> dict:
        return {"yaw_deg": round(self.yaw, 3), "pitch_deg": round(self.pitch, 3), "roll_deg": round(self.roll, 3),
                "model_to_camera": np.round(self.matrix, 6).reshape(-1).tolist(),
                "residual_px": round(self.residual_px, 3)}


FAILED = RoughPose(False, np.eye(3), np.zeros(3), float("nan"), float("nan"), float("nan"), float("inf"))


def estimate_pose(points2d: np.ndarray, model_points: np.ndarray, K: Intrinsics,
                  use: np.ndarray | None = None) -> RoughPose:
    """PnP of (N, 2) image points against (N, 3) model points (metres), on the ``use`` subset."""
    sel = np.isfinite(model_points).all(axis=1) & np.isfinite(points2d).all(axis=1)
    if use is not None:
        sel &= use
    obj = np.ascontiguousarray(model_points[sel], np.float64)
    img = np.ascontiguousarray(points2d[sel], np.float64)
    if len(obj) < 6:
        return FAILED
    dist = np.asarray(K.distortion, np.float64) if K.distortion else None
    ok, rvec, tvec = cv2.solvePnP(obj, img, K.matrix, dist, flags=cv2.SOLVEPNP_EPNP)
    if not ok or not np.isfinite(rvec).all():
        return FAILED
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K.matrix, dist, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    proj = cv2.projectPoints(obj, rvec, tvec, K.matrix, dist)[0].reshape(-1, 2)
    residual = float(np.median(np.linalg.norm(proj - img, axis=1)))
    z = obj @ R.T + t
    if not (z[:, 2] > 0).all():
        return FAILED
    yaw, pitch, roll = angles_from_rotation(R)
    return RoughPose(True, R, t, yaw, pitch, roll, residual)
