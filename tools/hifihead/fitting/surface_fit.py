"""Fit a linear shape basis and a rigid pose to a target surface (robust point-to-plane IRLS).

One solver, two users: the basis oracle (target: the ground-truth face) and optimize's depth
refinement (target: the views' fused depth). Each iteration pairs closest points in both
directions and solves the linearised problem in (coefficients, small rotation, translation)
jointly:

- data -> model: every target sample to its closest point on the model region, along the
  target's normal (the statistic 'score geometry' reports when the target is the truth);
- model -> data: every model-region vertex to its closest target point, along that point's
  normal, at ``reverse_weight`` (so the fit cannot hang surface where the target has none);
- a ridge prior sigma^2 ||c - prior||^2 (c ~ N(0, 1) per mode).

Residuals are re-weighted towards L1 (delta / sqrt(r^2 + delta^2)): a least-squares fit trades
the mean for the few worst points (eye corners, nostrils). Pairs farther than ``max_distance``
or on an open boundary do not count.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..register import rigid
from ..register.surface import Surface

FACE_REGION = "face_narrow"     # the model's face region both fits use (the scored region of ICT heads)


@dataclass
class Target:
    """points (M, 3) and unit normals (M, 3) to explain; surface: the same data as a mesh
    (for the model -> data pairs)."""

    points: np.ndarray
    normals: np.ndarray
    surface: Surface


@dataclass
class SurfaceFit:
    coefficients: np.ndarray      # (K,)
    transform: np.ndarray         # (4, 4) model -> target frame
    iterations: int
    history_mm: list[float] = field(default_factory=list)   # mean |data -> model| per iteration
    pairs: dict = field(default_factory=dict)


def _basis_rows(Bt: np.ndarray, corners: np.ndarray, bary: np.ndarray, normals: np.ndarray,
                chunk: int = 16384) -> np.ndarray:
    """(m, K) d(residual)/dc of points interpolated from ``corners`` (m, j) with ``bary`` (m, j),
    displaced along model-frame ``normals`` (m, 3): sum_j bary_j n . B[:, corner_j]. Chunked so
    that the (chunk, 3, K) gathers stay small."""
    out = np.empty((len(normals), Bt.shape[2]), Bt.dtype)
    normals = normals.astype(Bt.dtype)
    bary = bary.astype(Bt.dtype)
    for a in range(0, len(normals), chunk):
        sl = slice(a, a + chunk)
        acc = 0.0
        for j in range(corners.shape[1]):
            acc = acc + np.einsum("md,mdk->mk", normals[sl] * bary[sl, j:j + 1], Bt[corners[sl, j]])
        out[sl] = acc
    return out


def fit(mean: np.ndarray, basis: np.ndarray, triangles: np.ndarray, target: Target, transform: np.ndarray,
        coefficients: np.ndarray, *, iterations: int = 30, sigma_m: float = 0.0005,
        prior: np.ndarray | None = None, max_distance: float = 0.01, l1_delta_m: float = 1e-4,
        reverse_weight: float = 0.25, vertex_weight: np.ndarray | None = None, tol: float = 1e-3) -> SurfaceFit:
    """Fit ``mean + c . basis`` (model frame), placed by ``transform``, to ``target``.

    mean: (n, 3) model-region vertices; basis: (K, n, 3); triangles: (F, 3) into the region;
    transform: (4, 4) initial model -> target frame; coefficients: (K,) initial c; prior: (K,)
    the ridge prior's centre (default 0); vertex_weight: (n,) weight of each region vertex
    (data -> model pairs take their closest point's interpolated weight). Stops when the mean
    data -> model residual changes by less than ``tol`` (relative) or after ``iterations``.
    """
    B = np.asarray(basis, np.float64)
    # (n, 3, K) float32: rows gather fast; the normal equations of the many data -> model pairs
    # are summed in float32 (a Gauss-Newton step needs no more), the rest in float64
    Bt = np.ascontiguousarray(B.transpose(1, 2, 0), np.float32)
    mu = np.asarray(mean, np.float64)
    tris = np.asarray(triangles, np.int64)
    k = B.shape[0]
    c = np.asarray(coefficients, np.float64).copy()
    c0 = np.zeros(k) if prior is None else np.asarray(prior, np.float64)
    T = np.asarray(transform, np.float64).copy()
    vw = None if vertex_weight is None else np.asarray(vertex_weight, np.float64)
    G, Gn = target.points, target.normals
    history: list[float] = []
    it = -1
    keep = keep2 = np.zeros(0, bool)
    for it in range(iterations):
        X = mu + np.tensordot(c, B, axes=1)
        R, t = T[:3, :3], T[:3, 3]
        Y = X @ R.T + t
        o = Y.mean(axis=0)
        # model -> data
        c1 = target.surface.closest(Y)
        keep = (c1.distance <= max_distance) & ~c1.on_boundary
        n1 = c1.normal[keep]
        J1 = np.hstack([_basis_rows(Bt, np.flatnonzero(keep)[:, None], np.ones((len(n1), 1)), n1 @ R),
                        np.cross(Y[keep] - o, n1), n1])
        r1 = -((Y[keep] - c1.points[keep]) * n1).sum(axis=1)
        # data -> model
        c2 = Surface(Y, tris).closest(G)
        keep2 = (c2.distance <= max_distance) & ~c2.on_boundary
        tri = tris[c2.triangle[keep2]]                                  # (m, 3)
        bary = c2.bary[keep2]
        n2 = Gn[keep2] * np.sign((Gn[keep2] * c2.normal[keep2]).sum(axis=1, keepdims=True) + 1e-12)
        P = np.einsum("mj,mjd->md", bary, Y[tri])
        J2 = np.hstack([_basis_rows(Bt, tri, bary, n2 @ R), np.cross(P - o, n2).astype(np.float32),
                        n2.astype(np.float32)])
        r2 = -((P - G[keep2]) * n2).sum(axis=1)
        history.append(1e3 * float(np.abs(r2).mean()) if len(r2) else float("nan"))
        w1 = reverse_weight * l1_delta_m / np.sqrt(r1 ** 2 + l1_delta_m ** 2)
        w2 = l1_delta_m / np.sqrt(r2 ** 2 + l1_delta_m ** 2)
        if vw is not None:
            w1 *= vw[keep]
            w2 *= np.einsum("mj,mj->m", bary, vw[tri])
        J1 = J1.astype(np.float64)
        A = J1.T @ (J1 * w1[:, None]) + (J2.T @ (J2 * w2[:, None].astype(np.float32))).astype(np.float64)
        b = J1.T @ (w1 * r1) + J2.T.astype(np.float64) @ (w2 * r2)
        A[:k, :k] += sigma_m ** 2 * np.eye(k)
        b[:k] -= sigma_m ** 2 * (c - c0)
        A += 1e-12 * np.eye(len(A))
        d = np.linalg.solve(A, b)
        c = c + d[:k]
        delta = np.eye(4)
        rot = rigid.rodrigues(d[k:k + 3])
        delta[:3, :3] = rot
        delta[:3, 3] = o + d[k + 3:] - rot @ o
        T = delta @ T
        if len(history) >= 3 and abs(history[-2] - history[-1]) < tol * history[-1]:
            break
    return SurfaceFit(c, T, it + 1, history, {"model_to_data": int(keep.sum()), "data_to_model": int(keep2.sum())})
