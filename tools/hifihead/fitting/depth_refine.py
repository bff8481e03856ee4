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
   with ``views_move``, each non-front view also its own.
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
from .settings import Refine

FEATURE_REGIONS = ("nose", "mouth", "eyes")


@dataclass
class RefineResult:
    identity: np.ndarray          # (K,)
    poses: np.ndarray             # (B, 4, 4) model -> each view's camera
    info: dict                    # JSON-ready diagnostics


def feature_weights(model: package.MorphableModel, region: np.ndarray, weight: float) -> np.ndarray:
    """(n,) per region vertex: 1 + (weight - 1) x membership of the nose/mouth/eye regions."""
    m = np.zeros(model.n_vertices)
    for name in FEATURE_REGIONS:
        if name in model.regions:
            m = np.maximum(m, np.asarray(model.regions[name], np.float64))
    return 1.0 + (weight - 1.0) * m[region]


def _target(V: np.ndarray, F: np.ndarray, counts: list[dict], order: list[int], voxel: float) -> SF.Target:
    """The fused depth (vertices V, triangles F, views in order with ``counts``) as a grouped
    fit target: group g and surface g are view ``order[g]`` (group 0 stays put); each view
    thinned to one sample per voxel, and a sample seen by n views weighted 1/n, so that
    overlapping views do not count twice."""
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
    key = np.floor(V[idx] / voxel).astype(np.int64)
    _, inv, n = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return SF.Target(V[idx], normals[idx], surfaces, group, 1.0 / n[inv.ravel()])


def refine(model: package.MorphableModel, views_dir: Path, views: list[dict], poses: np.ndarray, front: int,
           identity: np.ndarray, s: Refine, drop: list[np.ndarray | None] | None = None) -> RefineResult:
    """Refine ``identity`` (K,) and the views' ``poses`` (B, 4, 4 model -> camera; ``views``
    are their views.json entries, ``front`` the reference) on the views' depth, less the
    pixels of ``drop`` (per view None or an (H, W) bool mask on its depth grid: facial hair)."""
    poses = np.asarray(poses, np.float64)
    k = len(identity)
    region, rtris = submesh(model.triangles, np.asarray(model.vertex_sets[SF.FACE_REGION]), model.n_vertices)
    mu = np.asarray(model.mean, np.float64)[region]
    basis = model.identity[:k][:, region]
    T_front = poses[front]
    placed = rigid.apply(T_front, mu + np.tensordot(np.asarray(identity, np.float64), basis, axes=1))
    to_front = [T_front @ np.linalg.inv(T) for T in poses]
    V, F, counts = DS.fused_depth(views_dir, views, to_front, Surface(placed, rtris), s.crop_mm * 1e-3,
                                  drop=drop)
    order = [front] + [b for b in range(len(views)) if b != front]
    target = _target(V, F, counts, order, s.voxel_mm * 1e-3)
    res = SF.fit(mu, basis, rtris, target, T_front, identity, iterations=s.iterations, sigma_m=s.sigma_mm * 1e-3,
                 max_distance=s.max_distance_mm * 1e-3, l1_delta_m=s.l1_delta_mm * 1e-3,
                 reverse_weight=s.reverse_weight, vertex_weight=feature_weights(model, region, s.feature_weight),
                 tol=s.tolerance, move_groups=s.views_move)
    correction = res.transform @ np.linalg.inv(T_front)                 # in the front camera
    # view b's depth now sits at D_b to_front_b in the front frame: model -> view b follows
    Dv = res.corrections[np.argsort(order)]                           # per view, in the views' order
    new_poses = np.stack([np.linalg.inv(Dv[b] @ tf) @ res.transform for b, tf in enumerate(to_front)])
    centre = placed.mean(axis=0)

    def moved_mm(D: np.ndarray) -> float:                               # how far D moves the face centre
        return 1e3 * float(np.linalg.norm(rigid.apply(D, centre[None])[0] - centre))

    view_moves = [{"group": v["group"], "deg": rigid.rotation_angle_deg(Dv[b]), "mm": moved_mm(Dv[b])}
                  for b, v in enumerate(views) if b != front]
    info = {"iterations": res.iterations, "mean_abs_mm_history": res.history_mm, "pairs": res.pairs,
            "depth_samples": int(len(target.points)), "fused_depth": counts, "view_corrections": view_moves,
            "correction_deg": rigid.rotation_angle_deg(correction), "correction_mm": moved_mm(correction),
            "identity_change": float(np.linalg.norm(res.coefficients - identity))}
    return RefineResult(res.coefficients, new_poses, info)
