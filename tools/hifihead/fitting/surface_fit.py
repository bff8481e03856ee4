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
or on an open boundary do not count. With ``outlier_scale`` the weights are also Geman-McClure's,
(s^2 / (r^2 + s^2))^2 with s = max(outlier_scale, 1.4826 x the median |r| of the data -> model
pairs) x ``outlier_k``: a pair many noise levels off (hair in front of the skin, a stray
surface) stops pulling instead of pulling with L1's constant force; the scale follows the
residuals down as the fit converges, never below the depth's own noise. With ``outer_bound``
the target is only an upper bound of the surface at some model vertices (near facial hair the
camera may see hair, and the skin lies behind it): a pair there pulls only while the model
stands in front of the target (a hinge), never toward it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from ..geometry import vertex_normals
from ..register import rigid
from ..register.surface import Surface, boundary_edge_mask

FACE_REGION = "face_narrow"     # the model's face region both fits use (the scored region of ICT heads)


@dataclass
class Target:
    """What the model is fitted to, in one frame.

    points (M, 3) and unit normals (M, 3): the samples to explain (data -> model pairs);
    surfaces: the same data as meshes, one per group (model -> data pairs); group: (M,) the
    group of each sample (None: one group); weights: (M,) per-sample weights (None: 1);
    model_normal: (M,) bool, samples whose own normal is not to be trusted (terraced depth):
    their residual is taken along the model's normal at the closest point (None: none).
    Groups are parts of the data that may move rigidly against each other (the views of a
    capture, whose relative poses are estimates): with ``fit(..., move_groups=True)`` every
    group but group 0 gets its own rigid correction.
    """

    points: np.ndarray
    normals: np.ndarray
    surfaces: list[Surface | None]
    group: np.ndarray | None = None
    weights: np.ndarray | None = None
    model_normal: np.ndarray | None = None


@dataclass
class SurfaceFit:
    coefficients: np.ndarray      # (K,)
    transform: np.ndarray         # (4, 4) model -> target frame
    iterations: int
    history_mm: list[float] = field(default_factory=list)   # mean |data -> model| per iteration (of its samples)
    pairs: dict = field(default_factory=dict)
    corrections: np.ndarray | None = None   # (G, 4, 4) rigid motion of each data group (group 0: identity)


def geman_mcclure(r: np.ndarray, scale: float) -> np.ndarray:
    """IRLS weights (M,) of the Geman-McClure loss r^2 / (r^2 + s^2) for residuals r (M,): 1 at 0,
    1/4 at r = s, ~ (s/r)^4 far out (an outlier's pull r w decays as r^-3)."""
    return (scale * scale / (r * r + scale * scale)) ** 2


def _twist(w: np.ndarray, o: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by axis-angle ``w`` about the point ``o``, then translation by ``w[3:]``."""
    D = np.eye(4)
    rot = rigid.rodrigues(w[:3])
    D[:3, :3] = rot
    D[:3, 3] = o + w[3:] - rot @ o
    return D


def _normal_rows(corners: np.ndarray, bary: np.ndarray, normals: np.ndarray, n: int) -> sparse.csr_matrix:
    """(m, 3n) sparse rows s with s . vec(B[:, :, j]) = d(residual)/dc_j for points interpolated
    from ``corners`` (m, j) with ``bary`` (m, j) and displaced along model-frame ``normals``
    (m, 3): row m holds bary_mj n_m at the columns 3 corner_mj + (0, 1, 2)."""
    m, j = corners.shape
    cols = (3 * np.asarray(corners, np.int32)[:, :, None] + np.arange(3, dtype=np.int32)).reshape(-1)
    vals = (np.asarray(bary, np.float64)[:, :, None] * np.asarray(normals, np.float64)[:, None, :]).reshape(-1)
    return sparse.csr_matrix((vals, cols, np.arange(0, 3 * j * m + 1, 3 * j, dtype=np.int32)), shape=(m, 3 * n))


def weighted_rows(J: sparse.spmatrix, w: np.ndarray) -> sparse.csr_matrix:
    """diag(w) J for a sparse (m, p) J and weights (m,): its rows scaled in place of a sparse
    product with the diagonal (the same values, one sparse product less)."""
    J = J.tocsr()
    return sparse.csr_matrix((J.data * np.repeat(w, np.diff(J.indptr)), J.indices, J.indptr), shape=J.shape)


def _accumulate(A: np.ndarray, b: np.ndarray, Bf: np.ndarray,
                sets: list[tuple[sparse.csr_matrix, np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """A += J^T diag(w) J and b += J^T (w r) over pair sets (S, P, w, r), each of m pairs with
    the Jacobian J = [S Bf, P]: S (m, 3n) from ``_normal_rows``, Bf (3n, K) the basis (row
    3v + d: vertex v, axis d), P (m, p) the pose columns. The coefficient block is
    Bf^T (sum S^T W S) Bf: S^T W S is a sparse (3n, 3n) matrix over neighbouring vertices, so
    the m x K Jacobian is never formed (the dense m x K^2 product took ~4x longer, in float32),
    and the sets share one product with the dense basis (each (3n, K) product costs as much as
    a set of 130k pairs' sparse work)."""
    k = Bf.shape[1]
    sets = [x for x in sets if x[0].shape[0]]
    if not sets:
        return
    M = SwP = Swr = None
    for S, P, w, r in sets:
        Sw = weighted_rows(S, w).T
        M = Sw @ S if M is None else M + Sw @ S
        SwP = Sw @ P if SwP is None else SwP + Sw @ P
        Swr = Sw @ r if Swr is None else Swr + Sw @ r
        A[k:, k:] += P.T @ (P * w[:, None])
        b[k:] += P.T @ (w * r)
    A[:k, :k] += Bf.T @ (M @ Bf)
    cross = Bf.T @ SwP
    A[:k, k:] += cross
    A[k:, :k] += cross.T
    b[:k] += Bf.T @ Swr


def _closest_over_groups(surfaces: list[Surface | None], D: np.ndarray, Y: np.ndarray):
    """Closest data point of each query (M, 3) over all groups, each queried in its own frame
    and moved by its correction D[g]: distance (M,), point (M, 3), normal (M, 3), on_boundary
    (M,), group (M,)."""
    best = None
    for g, surf in enumerate(surfaces):
        if surf is None:                         # a group with no data
            continue
        cg = surf.closest(rigid.apply(np.linalg.inv(D[g]), Y))
        q, nrm = rigid.apply(D[g], cg.points), cg.normal @ D[g, :3, :3].T
        if best is None:
            best = [cg.distance, q, nrm, cg.on_boundary, np.full(len(Y), g)]
            continue
        better = cg.distance < best[0]
        best[0] = np.where(better, cg.distance, best[0])
        best[1][better], best[2][better] = q[better], nrm[better]
        best[3] = np.where(better, cg.on_boundary, best[3])
        best[4][better] = g
    if best is None:
        raise ValueError("the target has no surface")
    return tuple(best)


def _predicted_mm(S: sparse.csr_matrix, P: np.ndarray, Bf: np.ndarray, d: np.ndarray, r: np.ndarray) -> float:
    """The mean |data -> model residual| (mm) the step ``d`` gives the pairs (S, P, r) of
    ``fit`` by the linearisation (the same pairs; new closest points move it further down)."""
    k = Bf.shape[1]
    return 1e3 * float(np.abs(r - (S @ (Bf @ d[:k]) + P @ d[k:])).mean()) if len(r) else float("nan")


def fit(mean: np.ndarray, basis: np.ndarray, triangles: np.ndarray, target: Target, transform: np.ndarray,
        coefficients: np.ndarray, *, iterations: int = 30, sigma_m: float | np.ndarray = 0.0005,
        prior: np.ndarray | None = None, max_distance: float = 0.01, l1_delta_m: float = 1e-4,
        reverse_weight: float = 0.25, vertex_weight: np.ndarray | None = None, tol: float = 1e-3,
        move_groups: bool = False, outlier_scale: float | None = None, outlier_k: float = 3.0,
        outer_bound: np.ndarray | None = None, coarse_iterations: int = 0, coarse_stride: int = 1) -> SurfaceFit:
    """Fit ``mean + c . basis`` (model frame), placed by ``transform``, to ``target``.

    mean: (n, 3) model-region vertices; basis: (K, n, 3); triangles: (F, 3) into the region;
    transform: (4, 4) initial model -> target frame; coefficients: (K,) initial c; sigma_m: the
    prior's sigma (scalar or (K,) per coefficient: bases of different units); prior: (K,)
    the ridge prior's centre (default 0); vertex_weight: (n,) weight of each region vertex
    (data -> model pairs take their closest point's interpolated weight); move_groups: solve
    a rigid correction of every target group but the first, jointly; outlier_scale: the
    residual noise level (metres) of the Geman-McClure weights (None: L1 weights only, see the
    module docstring); outer_bound: (n,) bool region vertices where the target is only an outer
    bound of the surface (facial hair stands in front of the skin): a pair there counts only
    while the model lies outside the target, along the model's outward normal. Stops when the
    mean data -> model residual changes by less than ``tol`` (relative), measured from the last
    step or predicted for this one by its linearisation (which spares the closest points of a
    step that would only confirm it), or after ``iterations``
    (with ``outer_bound``: after ``iterations``; that mean settles before the bounded region does).
    Before those, ``coarse_iterations`` steps pair only every ``coarse_stride``-th target sample
    (weighted ``coarse_stride`` x), at that fraction of the cost: the first steps move the model
    by millimetres, far more than the sparser sampling changes them; the stop test compares
    the all-sample iterations only (none with ``outer_bound``: those fits have no stop test to
    save iterations by).
    """
    # C order: a basis indexed by region vertices (model.identity[:k][:, region]) comes out
    # vertex-major, and each step's tensordot would copy it (~25 MB) to make it so
    B = np.ascontiguousarray(basis, np.float64)
    Bf = np.ascontiguousarray(B.transpose(1, 2, 0)).reshape(-1, B.shape[0])   # (3n, K), row 3v + d
    nv = B.shape[1]
    mu = np.asarray(mean, np.float64)
    tris = np.asarray(triangles, np.int64)
    k = B.shape[0]
    c = np.asarray(coefficients, np.float64).copy()
    c0 = np.zeros(k) if prior is None else np.asarray(prior, np.float64)
    T = np.asarray(transform, np.float64).copy()
    prior_w = np.broadcast_to(np.asarray(sigma_m, np.float64) ** 2, (k,))
    vw = None if vertex_weight is None else np.asarray(vertex_weight, np.float64)
    ob = None if outer_bound is None else np.asarray(outer_bound, bool)
    G0f, Gn0f = np.asarray(target.points, np.float64), np.asarray(target.normals, np.float64)
    ng = len(target.surfaces)
    grpf = np.zeros(len(G0f), np.int64) if target.group is None else np.asarray(target.group, np.int64)
    swf = np.ones(len(G0f)) if target.weights is None else np.asarray(target.weights, np.float64)
    mnf = None if target.model_normal is None else np.asarray(target.model_normal, bool)
    # coarse steps first; not with outer_bound, whose fits run all ``iterations`` (no stop test)
    nc = coarse_iterations if coarse_stride > 1 and ob is None else 0
    coarse = (np.arange(0, len(G0f), coarse_stride), float(coarse_stride))
    D = np.tile(np.eye(4), (ng, 1, 1))                                 # data group corrections
    free = ng - 1 if move_groups else 0                                 # groups 1.. move
    npar = k + 6 + 6 * free
    model_boundary = boundary_edge_mask(tris)                           # same topology every iteration
    history: list[float] = []
    it = -1
    keep = keep2 = np.zeros(0, bool)
    for it in range(nc + iterations):
        sel, scale = coarse if it < nc else (slice(None), 1.0)
        G0, Gn0, grp, sw = G0f[sel], Gn0f[sel], grpf[sel], swf[sel] * scale
        model_normal = None if mnf is None else mnf[sel]
        X = mu + np.tensordot(c, B, axes=1)
        R, t = T[:3, :3], T[:3, 3]
        Y = X @ R.T + t
        o = Y.mean(axis=0)
        if free:
            Rg = D[grp, :3, :3]
            G = np.einsum("mij,mj->mi", Rg, G0) + D[grp, :3, 3]
            Gn = np.einsum("mij,mj->mi", Rg, Gn0)
        else:
            G, Gn = G0, Gn0
        # model -> data
        dist1, q1, nrm1, bnd1, g1 = _closest_over_groups(target.surfaces, D, Y)
        keep = (dist1 <= max_distance) & ~bnd1
        n1, q1, g1 = nrm1[keep], q1[keep], g1[keep]
        S1 = _normal_rows(np.flatnonzero(keep)[:, None], np.ones((len(n1), 1)), n1 @ R, nv)
        P1 = np.zeros((len(n1), npar - k))                              # pose columns
        P1[:, 0:3] = np.cross(Y[keep] - o, n1)
        P1[:, 3:6] = n1
        r1 = -((Y[keep] - q1) * n1).sum(axis=1)
        # data -> model
        c2 = Surface(Y, tris, boundary_edge=model_boundary).closest(G)
        keep2 = (c2.distance <= max_distance) & ~c2.on_boundary
        tri = tris[c2.triangle[keep2]]                                  # (m, 3)
        bary = c2.bary[keep2]
        n2 = Gn[keep2] * np.sign((Gn[keep2] * c2.normal[keep2]).sum(axis=1, keepdims=True) + 1e-12)
        if model_normal is not None:
            n2 = np.where(model_normal[keep2, None], c2.normal[keep2], n2)
        P = np.einsum("mj,mjd->md", bary, Y[tri])
        Gk, g2 = G[keep2], grp[keep2]
        S2 = _normal_rows(tri, bary, n2 @ R, nv)
        P2 = np.zeros((len(n2), npar - k))
        P2[:, 0:3] = np.cross(P - o, n2)
        P2[:, 3:6] = n2
        if free:
            # a data point of group g moves with that group's correction: d(-q . n) = -(q - o) x n . w - n . v
            for J, pts, nn, gg in ((P1, q1, n1, g1), (P2, Gk, n2, g2)):
                rows = np.flatnonzero(gg > 0)
                Jg = np.hstack([-np.cross(pts[rows] - o, nn[rows]), -nn[rows]])
                J[rows[:, None], 6 * gg[rows, None] + np.arange(6)] = Jg     # group g's 6 columns
        r2 = -((P - Gk) * n2).sum(axis=1)
        history.append(1e3 * float(np.abs(r2).mean()) if len(r2) else float("nan"))
        w1 = reverse_weight * l1_delta_m / np.sqrt(r1 ** 2 + l1_delta_m ** 2)
        w2 = sw[keep2] * l1_delta_m / np.sqrt(r2 ** 2 + l1_delta_m ** 2)
        if outlier_scale is not None and len(r2):
            sc = outlier_k * max(outlier_scale, 1.4826 * float(np.median(np.abs(r2))))
            w1 = w1 * geman_mcclure(r1, sc)
            w2 = w2 * geman_mcclure(r2, sc)
        if ob is not None:              # one-sided there: a model point behind the target is free
            behind1 = ((q1 - Y[keep]) * vertex_normals(Y, tris)[keep]).sum(axis=1) >= 0
            w1 = np.where(ob[keep] & behind1, 0.0, w1)
            behind2 = ((Gk - P) * c2.normal[keep2]).sum(axis=1) >= 0
            w2 = np.where((np.einsum("mj,mj->m", bary, ob[tri].astype(np.float64)) > 0.5) & behind2, 0.0, w2)
        if vw is not None:
            w1 *= vw[keep]
            w2 *= np.einsum("mj,mj->m", bary, vw[tri])
        A, b = np.zeros((npar, npar)), np.zeros(npar)
        _accumulate(A, b, Bf, [(S1, P1, w1, r1), (S2, P2, w2, r2)])
        A[:k, :k] += np.diag(prior_w)
        b[:k] -= prior_w * (c - c0)
        A += 1e-12 * np.eye(len(A))
        d = np.linalg.solve(A, b)
        c = c + d[:k]
        T = _twist(d[k:k + 6], o) @ T
        for g in range(1, free + 1):
            D[g] = _twist(d[k + 6 * g:k + 6 * g + 6], o) @ D[g]
        if ob is None and len(history) >= 3 and it > nc and (
                abs(history[-2] - history[-1]) < tol * history[-1]
                or abs(history[-1] - _predicted_mm(S2, P2, Bf, d, r2)) < tol * history[-1]):
            break
    return SurfaceFit(c, T, it + 1, history, {"model_to_data": int(keep.sum()), "data_to_model": int(keep2.sum())},
                      D)
