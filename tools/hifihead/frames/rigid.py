"""Rigid motion between two 3D point sets: Umeyama / Arun least squares inside RANSAC, and a
point-to-plane ICP refinement on depth point clouds (numpy + OpenCV's exact k-d tree)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import NearestPoints
from ..register import rigid as register_rigid


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R (3, 3) and translation t (3,) with dst ~ R src + t (no scale)."""
    T = register_rigid.umeyama(src, dst, scale=False)
    return T[:3, :3], T[:3, 3]


@dataclass
class RigidFit:
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray           # (N,) bool
    rms_m: float                  # RMS residual of the inliers

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_fraction(self) -> float:
        return float(self.inliers.mean()) if len(self.inliers) else 0.0

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


def ransac_rigid(src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int = 200,
                 sample: int = 4, rng: np.random.Generator | None = None) -> RigidFit | None:
    """Robust dst ~ R src + t. Hypotheses from random ``sample``-point subsets (all scored at
    once, vectorised); the best consensus set is refitted until it stops changing."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    if n < max(3, sample):
        return None
    rng = rng or np.random.default_rng(0)
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :sample]      # distinct points per sample
    s, d = src[idx], dst[idx]                                                # (I, k, 3)
    ms, md = s.mean(axis=1, keepdims=True), d.mean(axis=1, keepdims=True)
    cov = np.einsum("ika,ikb->iab", d - md, s - ms)
    U, _, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U @ Vt))
    sign[sign == 0] = 1
    U[:, :, 2] *= sign[:, None]
    R = U @ Vt                                                               # (I, 3, 3)
    t = md[:, 0] - np.einsum("iab,ib->ia", R, ms[:, 0])
    resid = np.linalg.norm(np.einsum("iab,nb->ina", R, src) + t[:, None] - dst[None], axis=2)   # (I, N)
    counts = (resid < threshold).sum(axis=1)
    # ties: prefer the hypothesis with the smaller inlier residual
    score = counts - np.where(resid < threshold, resid, 0).sum(axis=1) / (threshold * n + 1e-12)
    best = int(np.argmax(score))
    inliers = resid[best] < threshold
    if inliers.sum() < 3:
        return None
    for _ in range(10):
        Rb, tb = umeyama(src[inliers], dst[inliers])
        r = np.linalg.norm(src @ Rb.T + tb - dst, axis=1)
        new = r < threshold
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
    Rb, tb = umeyama(src[inliers], dst[inliers])
    r = np.linalg.norm(src @ Rb.T + tb - dst, axis=1)
    return RigidFit(Rb, tb, inliers, float(np.sqrt(np.mean(r[inliers] ** 2))))


def icp_refine(src_points: np.ndarray, dst_points: np.ndarray, dst_normals: np.ndarray, init: np.ndarray,
               max_distance: float, iterations: int = 20) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP: the rigid T (4x4) with dst ~ T src, from ``init``.

    src_points (N, 3), dst_points (M, 3) with unit normals (M, 3), metres. Correspondences
    are nearest neighbours closer than the current distance gate, which shrinks from 3x
    ``max_distance`` to ``max_distance``; each step solves the linearised point-to-plane
    least squares (6 unknowns). Returns T, the fitness (share of src points with a partner
    within ``max_distance``) and their RMS point-to-plane distance."""
    src = np.asarray(src_points, np.float64)
    dst = np.asarray(dst_points, np.float64)
    nrm = np.asarray(dst_normals, np.float64)
    tree = NearestPoints(dst)
    T = np.asarray(init, np.float64).copy()
    gates = np.geomspace(3 * max_distance, max_distance, max(2, iterations // 2))
    gates = np.concatenate([gates, np.full(iterations - len(gates), max_distance)])
    for gate in gates:
        p = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=gate)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, n = p[ok], dst[j[ok]], nrm[j[ok]]
        r = ((p - q) * n).sum(axis=1)
        A = np.concatenate([np.cross(p, n), n], axis=1)                 # d r / d (omega, t)
        x = _solve_normal(A, -r)
        w, dt = x[:3], x[3:]
        th = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dR = np.eye(3) + (np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K if th > 1e-12 else K)
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = dR, dt
        T = step @ T
        if th < 2e-5 and np.linalg.norm(dt) < 2e-6 and gate <= max_distance:
            break
    p = src @ T[:3, :3].T + T[:3, 3]
    d, j = tree.query(p, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    if not ok.any():
        return T, 0.0, float("inf")
    r = ((p[ok] - dst[j[ok]]) * nrm[j[ok]]).sum(axis=1)
    return T, float(ok.mean()), float(np.sqrt(np.mean(r ** 2)))


def _solve_normal(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares x of A x ~ b (A (N, 6)) by the normal equations (a 6x6 solve: several times
    faster than an SVD of A); by the SVD when they are singular (a degenerate surface)."""
    try:
        return np.linalg.solve(A.T @ A, A.T @ b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, b, rcond=None)[0]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
