"""Initial shape fit: identity coefficients + per-view rigid poses from 3D landmarks.

Model:  y_vl = R_v (p_l(c)) + t_v,   p_l(c) = sum_k b_lk (mean + sum_j c_j S_j)[i_lk],
with y_vl the depth-lifted landmark l of view v (camera frame, metres). Cost (a MAP fit with
c ~ N(0, I) and isotropic landmark noise sigma):

    sum_vl w_vl ||R_v p_l(c) + t_v - y_vl||^2 / sigma^2  +  reg ||c||^2

solved by alternation, each step exact: poses by weighted Kabsch given c; c by ridge
regression given the poses (rotations preserve the residual's norm, so the observations are
mapped into model coordinates and the problem is linear). Huber re-weighting guards against
landmarks lifted onto the background. The jaw contour slides: each iteration its observed
points, mapped into the model frame, match the nearest point of the current shape's (extended)
jaw lines, kept only within ``contour_gate`` (a frontal outline point seen at the cheek matches
nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .landmarks import Correspondences, jaw_polyline, nearest_on_polylines, points_on


@dataclass
class ViewLandmarks:
    """One view's observations: fixed correspondences, and contour points (17, 3) camera
    frame (NaN = missing) with the indices allowed to slide in this view."""

    name: str
    fixed: Correspondences
    contour: np.ndarray
    contour_use: np.ndarray = field(default_factory=lambda: np.arange(17))


@dataclass
class ShapeFit:
    coeffs: np.ndarray                 # (K,)
    poses: list[np.ndarray]            # per view (4, 4) model -> camera
    rms_mm: list[float]                # per view weighted-inlier RMS landmark residual
    contour_matched: list[int]         # per view contour points matched on the jaw line
    history: list[float]               # cost per iteration


def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted rigid transform (4, 4) minimising sum w ||R src + t - dst||^2; src, dst (L, 3)."""
    w = np.asarray(w, np.float64) / max(float(np.sum(w)), 1e-30)
    ms, md = w @ src, w @ dst
    H = (src - ms).T @ ((dst - md) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, md - R @ ms
    return T


def basis_at(identity: np.ndarray, idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Identity basis at barycentric points: (K, L, 3) from identity (K, N, 3), idx/bary (L, 3)."""
    flat = np.unique(idx)
    sub = np.asarray(identity[:, flat], np.float64)            # only the needed vertices of the mmap
    pos = np.searchsorted(flat, idx)
    return np.einsum("lk,jlkd->jld", bary, sub[:, pos])


def fit_shape(mean: np.ndarray, identity: np.ndarray, vertex_sets: dict, views: list[ViewLandmarks],
              n_components: int | None = None, reg: float = 1.0, sigma: float = 0.003,
              iterations: int = 8, huber: float = 0.006, contour_weight: float = 1.0,
              contour_gate: float = 0.010, poses: list[np.ndarray] | None = None) -> ShapeFit:
    """Fit identity coefficients and per-view poses (see the module docstring).

    mean: (N, 3); identity: (K, N, 3) one std per mode; reg: prior weight (1 = MAP with
    landmark noise ``sigma`` metres); huber: residual (m) beyond which weights fall as 1/r.
    poses: optional initial model->camera (4, 4) per view, else Kabsch on the mean shape.
    """
    K = identity.shape[0] if n_components is None else min(n_components, identity.shape[0])
    identity = identity[:K]
    mean = np.asarray(mean, np.float64)
    chains = jaw_polyline(vertex_sets)
    chain_ids = np.unique(np.concatenate(chains))
    chain_basis = np.asarray(identity[:, chain_ids], np.float64)      # (K, C, 3)
    fixed_basis = [basis_at(identity, v.fixed.vertices, v.fixed.bary) for v in views]
    fixed_mean = [points_on(mean, v.fixed.vertices, v.fixed.bary) for v in views]
    c = np.zeros(K)
    if poses is None:
        poses = [kabsch(m, v.fixed.observed, v.fixed.weight) for m, v in zip(fixed_mean, views)]
    poses = [np.asarray(p, np.float64) for p in poses]
    history: list[float] = []
    matched = [0] * len(views)
    for it in range(iterations):
        # current shape on the jaw lines only (cheap): contour matches per view
        chain_v = np.zeros_like(mean)
        chain_v[chain_ids] = mean[chain_ids] + np.tensordot(c, chain_basis, axes=1)
        rows_A, rows_m, rows_x, rows_w = [], [], [], []
        per_view = []
        for i, v in enumerate(views):
            R, t = poses[i][:3, :3], poses[i][:3, 3]
            A, m, y, w = fixed_basis[i], fixed_mean[i], v.fixed.observed, v.fixed.weight
            obs = v.contour[v.contour_use]
            obs = obs[np.isfinite(obs).all(axis=1)]
            if len(obs):
                x_obs = (obs - t) @ R                                   # model frame
                ids, bary, dist = nearest_on_polylines(x_obs, chain_v, chains)
                keep = dist < contour_gate
                matched[i] = int(keep.sum())
                if keep.any():
                    pos = np.searchsorted(chain_ids, ids[keep])          # jaw ids are in chain_ids
                    Aj = np.einsum("lk,jlkd->jld", bary[keep], chain_basis[:, pos])
                    A = np.concatenate([A, Aj], axis=1)
                    m = np.concatenate([m, points_on(mean, ids[keep], bary[keep])])
                    y = np.concatenate([y, obs[keep]])
                    w = np.concatenate([w, np.full(int(keep.sum()), contour_weight)])
            p = m + np.tensordot(c, A, axes=1)
            # pose given shape (after the first pass, whose poses came from the mean)
            if it:
                poses[i] = kabsch(p, y, w * _huber(p @ poses[i][:3, :3].T + poses[i][:3, 3] - y, huber))
            R, t = poses[i][:3, :3], poses[i][:3, 3]
            x = (y - t) @ R
            w_eff = w * _huber(p - x, huber)
            rows_A.append(A), rows_m.append(m), rows_x.append(x), rows_w.append(w_eff)
            per_view.append((A, m, y, w_eff))
        A = np.concatenate(rows_A, axis=1)                              # (K, L, 3)
        r0 = np.concatenate(rows_x) - np.concatenate(rows_m)            # (L, 3)
        w = np.concatenate(rows_w) / sigma**2
        A2 = A.reshape(K, A.shape[1] * 3)
        Aw = A2 * np.repeat(w, 3)[None]
        lhs = Aw @ A2.T + reg * np.eye(K)
        c = _spd_solve(lhs, Aw @ r0.reshape(-1)) if K else c      # K = 0: rigid fit of the mean
        res = np.tensordot(c, A, axes=1) - r0
        history.append(float((w * (res**2).sum(1)).sum() + reg * c @ c))
    rms = []
    for i, v in enumerate(views):
        A_i, m_i, y_i, w_eff = per_view[i]
        p = m_i + np.tensordot(c, A_i, axes=1)
        r = np.linalg.norm(p @ poses[i][:3, :3].T + poses[i][:3, 3] - y_i, axis=1)
        rms.append(float(np.sqrt(np.sum(w_eff * r**2) / max(np.sum(w_eff), 1e-30)) * 1000))
    return ShapeFit(c, poses, rms, matched, history)


def _spd_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a symmetric positive-definite system (K is small) by Cholesky, in numpy (scipy.linalg
    would cost the command its import time)."""
    L = np.linalg.cholesky(a)
    return np.linalg.solve(L.T, np.linalg.solve(L, b))


def _huber(r: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weights (L,) for residual vectors (L, 3): 1 inside delta, delta/|r| beyond."""
    n = np.linalg.norm(r, axis=1)
    return np.minimum(1.0, delta / np.maximum(n, 1e-12))
