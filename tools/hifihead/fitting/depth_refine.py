"""Depth refinement: the identity and a rigid correction fitted to the views' fused depth.

Adam on the joint analysis-by-synthesis objective (``fitting.optimize``) stops short of the
depth's own optimum: on the evaluation captures this robust Gauss-Newton fit of the face region
to the fused depth, started from Adam's result, lowered the mean error after ICP by 33 % on the
ffhq-uv head and 21 % on the population heads (README, "Fitting evaluation"). So optimize ends
with this step:

1. every view's depth (full resolution, pixel-grid triangulated) is moved into the front camera
   with the optimised poses (front <- view = T_front T_view^-1) and cropped near the face;
2. each view is thinned to one sample per voxel and a sample n views share weighs 1/n (area
   weighting, not pixel-count weighting);
3. ``surface_fit.fit`` solves for (c, rigid) with the nose, mouth and eye regions weighted up
   (``feature_weight``; the regions the paper weights up too, and where a uniformly weighted
   fit leaves most of its error on these captures);
4. every view's pose gets the same rigid correction (the views' relative poses are kept), or,
   with ``views_move``, each non-front view also its own;
5. views whose depth is terraced (a quantisation step found) get the terraces' blur and grid
   forward-modelled in ``terrace_blur_passes`` more solves (``fitting.terrace_blur``).

Facial hair stands in front of the skin, so the depth there is not the face's: besides the
depth pixels of the (grown) hair mask, the model vertices under it in any view, and those
within ``hair_margin_mm`` of them (``hair_vertices``), get no pairs at all: the chin's shape
then comes from the rest of the face through the prior. Within ``hair_bound_mm`` the depth is
only an outer bound of the skin (hair the colour mask misses, e.g. over the lips it leaves out,
stands in front of it): pairs there pull only a model point that stands in front of the depth
(``surface_fit.fit(outer_bound=...)``). What hair still reaches past the margins is a
Geman-McClure outlier at ``outlier_k`` times the depth's estimated noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import vertex_normals
from ..model import package
from ..register import rigid
from ..register.surface import Surface, submesh
from . import depth_surface as DS
from . import surface_fit as SF
from . import terrace_blur as TB
from .settings import Refine

FEATURE_REGIONS = ("nose", "mouth", "eyes")


@dataclass
class RefineResult:
    identity: np.ndarray          # (K,)
    poses: np.ndarray             # (B, 4, 4) model -> each view's camera
    info: dict                    # JSON-ready diagnostics
    expression: np.ndarray | None = None   # (E,) the views' shared expression weights (None: not fitted)


def feature_weights(model: package.MorphableModel, region: np.ndarray, weight: float) -> np.ndarray:
    """(n,) per region vertex: 1 + (weight - 1) x membership of the nose/mouth/eye regions."""
    m = np.zeros(model.n_vertices)
    for name in FEATURE_REGIONS:
        if name in model.regions:
            m = np.maximum(m, np.asarray(model.regions[name], np.float64))
    return 1.0 + (weight - 1.0) * m[region]


def hair_vertices(vertices: np.ndarray, normals: np.ndarray, poses: np.ndarray, intrinsics: np.ndarray,
                  masks: list[np.ndarray | None], margin_m: float) -> np.ndarray:
    """(n,) bool: vertices (n, 3, model frame; unit normals (n, 3)) that face a view's camera and
    project into its facial-hair mask, grown by ``margin_m`` in model space. poses: (B, 4, 4)
    model -> camera; intrinsics: (B, 4) fx, fy, cx, cy of the masks' pixel grids; masks: per view
    None or an (S, S) bool mask."""
    hit = np.zeros(len(vertices), bool)
    for T, (fx, fy, cx, cy), m in zip(poses, intrinsics, masks):
        if m is None or not m.any():
            continue
        X = vertices @ T[:3, :3].T + T[:3, 3]
        facing = ((normals @ T[:3, :3].T) * X).sum(1) < 0
        z = np.maximum(X[:, 2], 1e-6)
        u = np.round(fx * X[:, 0] / z + cx).astype(np.int64)
        v = np.round(fy * X[:, 1] / z + cy).astype(np.int64)
        inside = facing & (u >= 0) & (v >= 0) & (u < m.shape[1]) & (v < m.shape[0])
        hit[inside] |= m[v[inside], u[inside]]
    if hit.any() and margin_m > 0:
        from scipy.spatial import cKDTree   # only with facial hair: scipy.spatial costs ~0.3 s to import
        near = cKDTree(vertices[hit]).query(vertices, distance_upper_bound=margin_m)[0]
        hit |= np.isfinite(near)
    return hit


def fused_target(V: np.ndarray, F: np.ndarray, counts: list[dict], order: list[int], voxel: float,
                 model_normal: list[bool] | None = None) -> SF.Target:
    """The fused depth (vertices V, triangles F, views in order with ``counts``) as a grouped
    fit target: group g and surface g are view ``order[g]`` (group 0 stays put); each view
    thinned to one sample per voxel, and a sample seen by n views weighted 1/n, so that
    overlapping views do not count twice. ``model_normal``: per view (views' order), its
    samples are paired along the model's normals (terraced depth)."""
    nv = np.array([c["vertices"] for c in counts])
    nt = np.array([c["triangles"] for c in counts])
    vo, to = np.concatenate([[0], np.cumsum(nv)]), np.concatenate([[0], np.cumsum(nt)])
    normals = vertex_normals(V, F)
    surfaces, idx, group = [], [], []
    for g, b in enumerate(order):
        if nt[b] == 0:
            surfaces.append(None)
            continue
        surfaces.append(Surface(V[vo[b]:vo[b + 1]], F[to[b]:to[b + 1]] - vo[b]))
        keep = vo[b] + DS.voxel_thin(V[vo[b]:vo[b + 1]], voxel)
        idx.append(keep)
        group.append(np.full(len(keep), g))
    idx, group = np.concatenate(idx), np.concatenate(group)
    _, inv, n = np.unique(DS.voxel_keys(V[idx], voxel), return_inverse=True, return_counts=True)
    along = None
    if model_normal is not None and any(model_normal):
        along = np.asarray([model_normal[b] for b in order])[group]
    return SF.Target(V[idx], normals[idx], surfaces, group, 1.0 / n[inv.ravel()], along)


def refine(model: package.MorphableModel, views_dir: Path, views: list[dict], poses: np.ndarray, front: int,
           identity: np.ndarray, s: Refine, drop: list[np.ndarray | None] | None = None,
           exclude: np.ndarray | None = None, noise_mm: float | None = None,
           outer_bound: np.ndarray | None = None, expressions: tuple[np.ndarray, np.ndarray] | None = None,
           steps_mm: list[float] | None = None) -> RefineResult:
    """Refine ``identity`` (K,) and the views' ``poses`` (B, 4, 4 model -> camera; ``views``
    are their views.json entries, ``front`` the reference) on the views' depth, less the
    pixels of ``drop`` (per view None or an (H, W) bool mask on its depth grid: facial hair),
    with no pairs at the model vertices of ``exclude`` ((N,) bool over the model: under facial
    hair, ``hair_vertices``) and one-sided ones at those of ``outer_bound`` ((N,) bool: near
    it, the depth an outer bound of the skin). ``noise_mm``: the depth's estimated noise, the floor of the
    Geman-McClure scale (``s.outlier_k`` = 0 or None: L1 weights only). ``expressions``:
    (basis (E, N, 3), initial weights (E,)): one expression shared by the views is fitted
    jointly (prior sigma ``s.expression_sigma_mm``), so that a smile in the depth is not
    explained by the identity. ``steps_mm``: per view the terrace step its depth quality
    found (0: none); with ``s.terrace_blur`` the blur of the terraced views is estimated and
    forward-modelled in ``s.terrace_blur_passes`` more solves (``fitting.terrace_blur``)."""
    poses = np.asarray(poses, np.float64)
    k = len(identity)
    region, rtris = submesh(model.triangles, np.asarray(model.vertex_sets[SF.FACE_REGION]), model.n_vertices)
    mu = np.asarray(model.mean, np.float64)[region]
    basis = np.ascontiguousarray(model.identity[:k][:, region])     # C order (see surface_fit.fit)
    start = np.asarray(identity, np.float64)
    sigma = np.full(k, s.sigma_mm * 1e-3)
    if expressions is not None:         # fitted with the identity, so that it does not absorb them
        basis = np.concatenate([basis, np.asarray(expressions[0])[:, region]])
        start = np.concatenate([start, np.asarray(expressions[1], np.float64)])
        sigma = np.concatenate([sigma, np.full(len(expressions[1]), s.expression_sigma_mm * 1e-3)])
    vw = feature_weights(model, region, s.feature_weight)
    if exclude is not None:
        vw = np.where(exclude[region], 0.0, vw)
    robust = s.outlier_k > 0 and noise_mm is not None and np.isfinite(noise_mm)
    order = [front] + [b for b in range(len(views)) if b != front]

    def solve(c0: np.ndarray, P: np.ndarray, offsets: list | None, terraced: list[bool] | None = None,
              coarse: bool = False):
        """One Gauss-Newton fit from coefficients c0 and poses P, with ``s.coarse_iterations``
        first when ``coarse`` (a start far from the fit): (fit, new poses, the views' depth
        motions in the front frame (B, 4, 4), counts, samples)."""
        placed = rigid.apply(P[front], mu + np.tensordot(c0, basis, axes=1))
        to_front = [P[front] @ np.linalg.inv(T) for T in P]
        V, F, counts = DS.fused_depth(views_dir, views, to_front, Surface(placed, rtris), s.crop_mm * 1e-3,
                                      drop=drop, offsets=offsets)
        target = fused_target(V, F, counts, order, s.voxel_mm * 1e-3, terraced)
        res = SF.fit(mu, basis, rtris, target, P[front], c0, iterations=s.iterations, sigma_m=sigma,
                     max_distance=s.max_distance_mm * 1e-3, l1_delta_m=s.l1_delta_mm * 1e-3,
                     reverse_weight=s.reverse_weight, vertex_weight=vw, tol=s.tolerance, move_groups=s.views_move,
                     outlier_scale=noise_mm * 1e-3 if robust else None, outlier_k=s.outlier_k,
                     outer_bound=None if outer_bound is None else outer_bound[region],
                     coarse_iterations=s.coarse_iterations if coarse else 0, coarse_stride=s.coarse_stride)
        # view b's depth now sits at D_b to_front_b in the front frame: model -> view b follows
        Dv = res.corrections[np.argsort(order)]                       # per view, in the views' order
        new = np.stack([np.linalg.inv(Dv[b] @ tf) @ res.transform for b, tf in enumerate(to_front)])
        return res, new, Dv, counts, len(target.points)

    terraced = s.terrace_blur and steps_mm is not None and any(q > 0 for q in steps_mm)
    along = [q > 0 and s.terrace_model_normals for q in steps_mm] if terraced else None
    res, new_poses, Dv, counts, samples = solve(start, poses, None, along, coarse=True)   # the passes start at a fit
    terraces = None
    iterations = [res.iterations]
    if terraced and s.terrace_blur_passes > 0:
        # the whole face is drawn, not just the fitted region: the filter blurred the region's
        # edges with the depth around them, and the data around it enters the fit too
        near, ftris = s.terrace_blur_near_mm * 1e-3, np.asarray(model.triangles)[model.face_triangles()]
        full = [np.asarray(model.identity[:k])] + ([] if expressions is None else [np.asarray(expressions[0])])
        full = np.concatenate(full)

        def face(c: np.ndarray) -> np.ndarray:                         # (N, 3) model frame
            return np.asarray(model.mean, np.float64) + np.tensordot(c, full, axes=1)

        terraces = TB.estimate(views_dir, views, new_poses, face(res.coefficients), ftris, steps_mm, near)
        for _ in range(s.terrace_blur_passes if any(t is not None for t in terraces) else 0):
            offsets = TB.offsets(views_dir, views, new_poses, face(res.coefficients), ftris, terraces,
                                 s.terrace_blur_quantised, drop)
            res, new_poses, D2, counts, samples = solve(res.coefficients, new_poses, offsets, along)
            Dv = D2 @ Dv                  # view b's depth: to_front_new = D to_front_old, composed
            iterations.append(res.iterations)
    centre = rigid.apply(poses[front], mu + np.tensordot(start, basis, axes=1)).mean(axis=0)

    def moved_mm(D: np.ndarray) -> float:                               # how far D moves the face centre
        return 1e3 * float(np.linalg.norm(rigid.apply(D, centre[None])[0] - centre))

    correction = res.transform @ np.linalg.inv(poses[front])           # in the front camera
    view_moves = [{"group": v["group"], "deg": rigid.rotation_angle_deg(Dv[b]), "mm": moved_mm(Dv[b])}
                  for b, v in enumerate(views) if b != front]
    info = {"iterations": int(sum(iterations)), "mean_abs_mm_history": res.history_mm,
            "pairs": res.pairs, "depth_samples": int(samples), "fused_depth": counts, "view_corrections": view_moves,
            "correction_deg": rigid.rotation_angle_deg(correction), "correction_mm": moved_mm(correction),
            "identity_change": float(np.linalg.norm(res.coefficients[:k] - identity)),
            "hair_vertices_excluded": int(exclude[region].sum()) if exclude is not None else 0,
            "hair_vertices_bounded": int(outer_bound[region].sum()) if outer_bound is not None else 0}
    if terraces is not None:
        info["terrace_blur"] = {"views": [None if t is None else t.to_dict() for t in terraces],
                                "iterations": iterations}
    expression = None
    if expressions is not None:
        expression = np.maximum(res.coefficients[k:], 0.0)       # blendshape weights are >= 0
        info["expression"] = expression.tolist()
    return RefineResult(res.coefficients[:k], new_poses, info, expression)
