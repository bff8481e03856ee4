"""Vertex refinement: the face's geometry beyond any basis, as a per-vertex offset.

After the depth refinement (``fitting.depth_refine``) the fitted face is the best the shape
basis can do; the remaining difference to the views' fused depth is detail no basis spans
(and noise). This step moves every skin vertex of face_A u intermediate_C along its normal,
h (n,) in mm, by one sparse linear least-squares problem per iteration (IRLS / Gauss-Newton,
closest points re-paired each time):

    sum_s w_s rho(n_s . (P_s(h) - g_s))         depth sample g_s -> model, point-to-plane
  + reverse_weight sum_i w_i rho(n_i . (X_i(h) - q_i))   model vertex -> closest depth point
  + smooth sum_i |(L h)_i|^2 + ridge |h|^2

(the vertex -> depth term is off by default, ``reverse_weight`` 0: it pulled the walls no view
sees, the lip seam and the nostrils, onto the depth in front of them; pairs farther apart than
``max_distance_mm``, 1.5, do not count) with rho the same IRLS towards L1 as the depth
refinement (delta ``l1_delta_mm``), w_s the
sample's area weight (``depth_refine``'s voxel thinning: one sample per voxel, 1/n when n
views share it) times its view's MAP weight (depth_noise_reference / sigma)^2 from the
views' estimated depth noise (``fitting.quality``), and L the degree-normalised graph
Laplacian (h_i minus the mean of its neighbours): a thin-plate prior on the offset, not on
the shape, so the basis shape's own curvature costs nothing. Vertices outside the refined set
are held at zero (Dirichlet), so the offset fades smoothly into the rest of the head.

Every view but the front one also gets a rigid correction (``move_views``), solved jointly
with h: optimize's relative poses were fitted with the basis shape, whose misfit they partly
absorb (on the seed-5000 test heads they are off by 0.1-0.7 deg / 0.1-0.7 mm against the
truth), so their depth disagrees by a few tenths of a millimetre where the views overlap; the
samples and surface of view g move by the twist (w_g, t_g), linearised about the face centre.

The result is an identity offset: ``mesh = model.shape(identity) + offset`` (same topology),
under which the rig adds its blendshapes; optimize writes it into mesh.ply and as
``identity_offset.npy`` (N, 3) float32, model coordinates, metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import LinearOperator, cg

from ..geometry import vertex_normals
from ..head.complete import graph_laplacian
from ..model import package
from ..register import rigid
from ..register.surface import Surface, boundary_edge_mask, boundary_vertex_mask, submesh
from . import depth_refine
from . import depth_surface as DS
from . import surface_fit as SF
from . import terrace_blur as TB
from .settings import VertexRefine

SKIN_PARTS = ("face", "head_neck")
REGIONS = ("face_A", "intermediate_C")


@dataclass
class VertexRefineResult:
    offset: np.ndarray            # (N, 3) model coordinates, metres (0 outside the refined set)
    info: dict                    # JSON-ready diagnostics


def refined_vertices(model: package.MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the refinement moves, (n,) ids: skin (face, head_neck parts) in face_A u
    intermediate_C but the lid margins (open skin edges in the eye regions); and the skin
    triangles (F, 3, full ids) their surface and normals use."""
    skin_t = np.isin(model.triangle_part, [model.part_names.index(p) for p in SKIN_PARTS])
    tris = np.asarray(model.triangles, np.int64)[skin_t]
    in_region = np.zeros(model.n_vertices, bool)
    for r in REGIONS:
        in_region |= np.asarray(model.regions[r]) > 0
    on_skin = np.zeros(model.n_vertices, bool)
    on_skin[tris.ravel()] = True
    # the lid margins stay put: complete-head seats the eyeballs on them and the rig's blinks
    # close them; moved toward the depth of the eyeball they would cut into it
    eyes = np.asarray(model.regions["eyes"]) > 0 if "eyes" in model.regions else np.zeros(model.n_vertices, bool)
    margin = boundary_vertex_mask(tris, model.n_vertices) & eyes
    return np.flatnonzero(in_region & on_skin & ~margin), tris


def smoothness(triangles: np.ndarray, n_vertices: int, ids: np.ndarray) -> sparse.csr_matrix:
    """(n, n) Q = L^T L of the degree-normalised graph Laplacian (rows: ``ids``; columns outside
    ``ids`` dropped, i.e. those vertices' offsets are zero)."""
    lap = graph_laplacian(triangles, n_vertices)
    deg = np.maximum(lap.diagonal(), 1.0)
    ln = (sparse.diags(1.0 / deg) @ lap).tocsr()[ids][:, ids]
    return (ln.T @ ln).tocsr()


def _rows(n: int, cols: np.ndarray, vals: np.ndarray, size: int) -> sparse.csr_matrix:
    """(n, size) sparse Jacobian with ``cols``/``vals`` (n, j) per row."""
    r = np.repeat(np.arange(n), cols.shape[1])
    return sparse.csr_matrix((vals.ravel(), (r, cols.ravel())), shape=(n, size))


def solve(base: np.ndarray, normals: np.ndarray, triangles: np.ndarray, Q: sparse.spmatrix,
          target: SF.Target, point_weights: np.ndarray, group_weights: np.ndarray,
          s: VertexRefine) -> tuple[np.ndarray, np.ndarray, dict]:
    """Normal offsets h (n,) metres of the surface ``base`` (n, 3) with unit ``normals`` (n, 3)
    and ``triangles`` (F, 3) into it, fitted to the grouped depth ``target`` (samples ``points``
    (M, 3) / unit ``normals`` / ``group`` (M,), one surface per group), the samples weighted
    by ``point_weights`` (M,), each group's surface by ``group_weights`` (G,); ``Q`` (n, n) the
    smoothness form; all in one frame. With ``s.move_views`` every group but group 0 (the
    front view) gets a rigid correction, solved jointly with h: the views' poses were fitted
    with the basis shape, whose misfit they partly absorbed. Returns h, the corrections
    (G, 4, 4) and diagnostics. Units inside: mm (rotations in radians)."""
    n = len(base)
    G0, Gn0 = np.asarray(target.points, np.float64), np.asarray(target.normals, np.float64)
    grp = np.zeros(len(G0), np.int64) if target.group is None else np.asarray(target.group, np.int64)
    ng = len(target.surfaces)
    free = ng - 1 if s.move_views else 0
    npar = n + 6 * free
    D = np.tile(np.eye(4), (ng, 1, 1))
    o = base.mean(axis=0)
    h = np.zeros(n)
    boundary = boundary_edge_mask(triangles)
    delta = s.l1_delta_mm
    reg = sparse.block_diag([s.smooth * Q + s.ridge * sparse.identity(n),
                             s.pose_ridge * sparse.identity(6 * free)]).tocsr() if free else \
        (s.smooth * Q + s.ridge * sparse.identity(n)).tocsr()
    history, pairs = [], {}
    for _ in range(s.iterations):
        X = base + h[:, None] * 1e-3 * normals
        G = np.einsum("mij,mj->mi", D[grp, :3, :3], G0) + D[grp, :3, 3]
        Gn = np.einsum("mij,mj->mi", D[grp, :3, :3], Gn0)
        # depth sample -> model
        c = Surface(X, triangles, boundary_edge=boundary).closest(G)
        ok = (c.distance <= s.max_distance_mm * 1e-3) & ~c.on_boundary
        tri = triangles[c.triangle[ok]]
        ns = Gn[ok] * np.sign((Gn[ok] * c.normal[ok]).sum(1, keepdims=True) + 1e-12)
        r1 = 1e3 * ((c.points[ok] - G[ok]) * ns).sum(1)
        J1 = _rows(len(tri), tri, c.bary[ok] * np.einsum("md,mjd->mj", ns, normals[tri]), npar)
        w1 = point_weights[ok] * delta / np.sqrt(r1 ** 2 + delta ** 2)
        # model vertex -> depth, each view's surface where its correction puts it (off at weight 0:
        # no BVH queries)
        J2, r2, w2, ok2 = _reverse_pairs(target, D, X, normals, group_weights, o, n, npar, free, s)
        if free:
            # a depth point of group g moves with its correction: d r = -((q - o) x n) . w - n . t
            J1 = J1 + _pose_rows(G[ok], ns, grp[ok], o, n, npar)
        history.append(float(np.abs(r1).mean()) if len(r1) else float("nan"))
        pairs = {"samples_to_model": int(ok.sum()), "model_to_depth": int(ok2.sum())}
        # r(x') = r + J (x' - x), x = (h, 0): minimise sum w r(x')^2 + x'^T reg x'
        x = np.concatenate([h, np.zeros(6 * free)])
        A = (SF.weighted_rows(J1, w1).T @ J1 + SF.weighted_rows(J2, w2).T @ J2 + reg).tocsr()
        b = J1.T @ (w1 * (J1 @ x - r1)) + J2.T @ (w2 * (J2 @ x - r2))
        # SPD, the offsets' block diagonally dominated by the data: CG from the last h converges
        # in tens of steps (a sparse LU of the thin-plate system takes ~20x longer), preconditioned
        # by the diagonal there and by the exact 6x6 block of each view's correction
        x, _ = cg(A, b, x0=x, rtol=s.cg_tolerance, maxiter=2000, M=_preconditioner(A, n, free))
        h = x[:n]
        for g in range(1, free + 1):
            w = x[n + 6 * (g - 1):n + 6 * g]
            D[g] = SF._twist(np.concatenate([w[:3], 1e-3 * w[3:]]), o) @ D[g]
    return h * 1e-3, D, {"mean_abs_mm_history": history, "pairs": pairs}


def _reverse_pairs(target: SF.Target, D: np.ndarray, X: np.ndarray, normals: np.ndarray,
                   group_weights: np.ndarray, o: np.ndarray, n: int, npar: int, free: int,
                   s: VertexRefine) -> tuple[sparse.csr_matrix, np.ndarray, np.ndarray, np.ndarray]:
    """The vertex -> depth term of ``solve`` at the surface ``X`` (n, 3): Jacobian (m, npar),
    residuals (m,) mm, IRLS weights (m,) and the paired vertices (n,) bool; empty at
    ``s.reverse_weight`` 0."""
    if s.reverse_weight <= 0:
        return sparse.csr_matrix((0, npar)), np.zeros(0), np.zeros(0), np.zeros(n, bool)
    dist2, q2, n2, bnd2, g2 = SF._closest_over_groups(target.surfaces, D, X)
    ok2 = (dist2 <= s.max_distance_mm * 1e-3) & ~bnd2
    r2 = 1e3 * ((X[ok2] - q2[ok2]) * n2[ok2]).sum(1)
    idx = np.flatnonzero(ok2)
    J2 = _rows(len(idx), idx[:, None], (n2[ok2] * normals[ok2]).sum(1, keepdims=True), npar)
    w2 = s.reverse_weight * group_weights[g2[ok2]] * s.l1_delta_mm / np.sqrt(r2 ** 2 + s.l1_delta_mm ** 2)
    if free:
        J2 = J2 + _pose_rows(q2[ok2], n2[ok2], g2[ok2], o, n, npar)
    return J2, r2, w2, ok2


def _pose_rows(q: np.ndarray, nrm: np.ndarray, group: np.ndarray, o: np.ndarray, n: int,
               npar: int) -> sparse.csr_matrix:
    """(m, npar) Jacobian of point-to-plane residuals (mm) at depth points ``q`` (m, 3, metres)
    with normals ``nrm`` in ``group`` (m,) wrt the corrections (rotation about ``o``, rad;
    translation, mm) of groups 1.. at columns n + 6 (g - 1) ...; group 0 rows stay empty."""
    rows = np.flatnonzero(group > 0)
    vals = np.hstack([-np.cross(1e3 * (q[rows] - o), nrm[rows]), -nrm[rows]])
    cols = n + 6 * (group[rows] - 1)[:, None] + np.arange(6)
    return sparse.csr_matrix((vals.ravel(), (np.repeat(rows, 6), cols.ravel())), shape=(len(q), npar))


def _preconditioner(A: sparse.csr_matrix, n: int, free: int) -> LinearOperator:
    """Jacobi on the first ``n`` unknowns, the inverse 6x6 diagonal blocks on the rest."""
    d = 1.0 / A.diagonal()[:n]
    blocks = [np.linalg.inv(A[n + 6 * g:n + 6 * g + 6, n + 6 * g:n + 6 * g + 6].toarray()) for g in range(free)]

    def apply(r):
        r = np.asarray(r).ravel()
        out = np.empty_like(r)
        out[:n] = d * r[:n]
        for g, B in enumerate(blocks):
            out[n + 6 * g:n + 6 * g + 6] = B @ r[n + 6 * g:n + 6 * g + 6]
        return out
    return LinearOperator(A.shape, matvec=apply)


def refine(model: package.MorphableModel, views_dir: Path, views: list[dict], poses: np.ndarray, front: int,
           identity: np.ndarray, sigma_mm: list[float], s: VertexRefine, noise_reference_mm: float,
           drop: list[np.ndarray | None] | None = None,
           terraces: list | None = None) -> VertexRefineResult:
    """The identity offset (N, 3) of the fitted face ``model.shape(identity)`` placed in the
    views by ``poses`` (B, 4, 4 model -> camera; ``views`` their views.json entries, ``front``
    the reference), toward the views' fused depth less ``drop`` (per view None or an (H, W)
    bool mask of depth pixels: facial hair). ``sigma_mm`` (B,): each view's estimated depth
    noise (nan: unknown); a view noisier than ``noise_reference_mm`` counts (ref / sigma)^2.
    ``terraces``: per view None or the ``terrace_blur.Terraces`` the depth refinement found
    (forward-modelled here too; the other views get the filter blur their entry records,
    ``depth_blur_px``, with ``s.filter_blur``)."""
    t0 = time.perf_counter()
    poses = np.asarray(poses, np.float64)
    ids, skin = refined_vertices(model)
    full = model.shape(np.asarray(identity, np.float64))
    normals_model = vertex_normals(full, skin)[ids]
    T = poses[front]
    sub, tris = submesh(skin, ids, model.n_vertices)          # sub == ids (sorted)
    placed = rigid.apply(T, full[ids])
    normals = normals_model @ T[:3, :3].T
    to_front = [T @ np.linalg.inv(P) for P in poses]
    per_view = [t if t is not None else filter_blur(v) if s.filter_blur else None
                for v, t in zip(views, terraces or [None] * len(views))]
    offsets = blur_offsets(model, views_dir, views, poses, full, per_view, drop) \
        if any(t is not None for t in per_view) else None
    V, F, counts = DS.fused_depth(views_dir, views, to_front, Surface(placed, tris), s.crop_mm * 1e-3, drop=drop,
                                  offsets=offsets)
    order = [front] + [b for b in range(len(views)) if b != front]
    target = depth_refine.fused_target(V, F, counts, order, s.voxel_mm * 1e-3)
    sig = np.array([x if x is not None and np.isfinite(x) else noise_reference_mm for x in sigma_mm], np.float64)
    view_w = np.minimum(1.0, (noise_reference_mm / np.maximum(sig, 1e-6)) ** 2)
    prior = prior_scale(sig, s.prior_noise_mm)
    s = replace(s, smooth=s.smooth * prior, ridge=s.ridge * prior)
    sample_w = target.weights * view_w[np.asarray(order)][target.group]
    t_data = time.perf_counter()
    Q = smoothness(skin, model.n_vertices, ids)
    h, D, info = solve(placed, normals, tris, Q, target, sample_w, view_w[np.asarray(order)], s)
    offset = np.zeros((model.n_vertices, 3))
    offset[ids] = h[:, None] * normals_model
    a = np.abs(h) * 1e3
    info.update({"vertices": int(len(ids)), "depth_samples": int(len(target.points)),
                 "blur": [None if t is None else t.to_dict() for t in per_view],
                 "view_weights": {v["group"]: float(w) for v, w in zip(views, view_w)}, "prior_scale": prior,
                 "view_corrections": {views[b]["group"]: {"rotation_deg": rigid.rotation_angle_deg(D[g]),
                                                          "moves_face_mm": _moved_mm(D[g], placed),
                                                          "front_camera": D[g].reshape(-1).tolist()}
                                      for g, b in enumerate(order) if g > 0 and s.move_views},
                 "offset_mm": {"mean_abs": float(a.mean()), "p90_abs": float(np.percentile(a, 90)),
                               "max_abs": float(a.max())},
                 "timings": {"fused_depth_s": t_data - t0, "solve_s": time.perf_counter() - t_data}})
    return VertexRefineResult(offset, info)


def filter_blur(view: dict):
    """The ``terrace_blur.Terraces`` (no step) of the filter blur a views.json entry records
    (``depth_blur_px``), or None without one (views written before it was recorded: none)."""
    b = float(view.get("depth_blur_px") or 0.0)
    return TB.Terraces(0.0, 0.0, b) if b > 0 else None


def blur_offsets(model: package.MorphableModel, views_dir: Path, views: list[dict], poses: np.ndarray,
                 shape: np.ndarray, terraces: list, drop: list[np.ndarray | None] | None) -> list[np.ndarray | None]:
    """Per view None or the (H, W) correction z_m - G * Q(z_m) of its depth
    (``terrace_blur.blur_offset``; Q only for terraces with a step) for the model ``shape``
    (N, 3, model frame) placed by ``poses`` (B, 4, 4), ``terraces`` per view (None: left as
    it is). select-frames' bilateral filter (and the fusion's resampling) act on the face as a
    Gaussian of ~1 depth pixel, which rounds the nose, lips and eye corners by a few tenths of
    a millimetre; corrected, the refinement fits the data the unblurred face would have given.
    The basis shape stands in for the face: the correction depends on its curvature, which the
    basis already has to ~0.3 mm (the refined shape in a second pass: 0.126 -> 0.123 mm on the
    tuning heads, for another solve)."""
    ftris = np.asarray(model.triangles)[model.face_triangles()]
    return TB.offsets(views_dir, views, poses, shape, ftris, terraces, True, drop)


def prior_scale(sigma_mm: np.ndarray, prior_noise_mm: float) -> float:
    """Scale of the offset's prior (smooth, ridge) for views of estimated depth noise ``sigma_mm``
    (B,): MAP, the data term weighs 1 / sigma^2 against a fixed prior, so depth cleaner than
    the ``prior_noise_mm`` the prior was tuned at gets a lighter prior, by (median sigma /
    prior_noise)^2; never a heavier one (noisier views already count less, ``view_w``)."""
    if prior_noise_mm <= 0 or not len(sigma_mm):
        return 1.0
    return float(min(1.0, (np.median(sigma_mm) / prior_noise_mm) ** 2))


def _moved_mm(D: np.ndarray, points: np.ndarray) -> float:
    """Mean displacement (mm) of ``points`` (n, 3) under the rigid ``D`` (4, 4)."""
    return float(1e3 * np.linalg.norm(rigid.apply(D, points) - points, axis=1).mean())


def after_optimize(model: package.MorphableModel, views_dir: Path, vdoc: dict, crops: list, poses: np.ndarray,
                   identity: np.ndarray, depth_quality: list | None, s,
                   refine_info: dict | None = None) -> tuple[np.ndarray | None, dict | None, list[str]]:
    """optimize's last step: (offset (N, 3) or None, diagnostics or None, notes) for the
    optimised ``identity`` and ``poses`` (B, 4, 4) of the ``crops`` (``fitting.crops.ViewCrop``)
    with settings ``s`` (``fitting.settings.Settings``); ``refine_info``: the depth
    refinement's diagnostics (its terraces, when it found some, are forward-modelled here too)."""
    from ..errors import InputError
    vr = s.vertex_refine
    if not vr.enabled:
        return None, None, []
    if s.expressions:
        return None, None, ["vertex refinement skipped: it fits the neutral shape, and expressions are on"]
    if s.weights.depth <= 0:                # the fit was asked not to follow the depth
        return None, None, ["vertex refinement skipped: the depth weight is 0"]
    used = {v["group"]: v for v in vdoc["views"]}
    front = next((i for i, v in enumerate(crops) if v.group == "front"), 0)
    sigma = [q.sigma_mm for q in depth_quality] if depth_quality else [float("nan")] * len(crops)
    try:
        found = ((refine_info or {}).get("terrace_blur") or {}).get("views")
        terraces = [None if t is None else TB.Terraces(**t) for t in found] \
            if found is not None and len(found) == len(crops) else None
        r = refine(model, views_dir, [used[v.group] for v in crops], poses, front, identity, sigma, vr,
                   s.depth_noise_reference_mm, drop=[v.hair_mask_depth for v in crops], terraces=terraces)
    except InputError as e:                 # e.g. depth almost all holes: keep the basis shape
        return None, None, [f"vertex refinement skipped: {e}"]
    return r.offset, r.info, []
