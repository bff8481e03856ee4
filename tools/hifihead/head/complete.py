"""Head completion (paper, "Head Completion"): the head model's coefficients by ridge
regression to the fitted face on B u D, B u C from the model, A from the fitted face.

Regions (``model.regions``): A = the fitted face (what the RGB-D fit constrains),
B = back head and neck, C = the intermediate band (ears, temples, forehead top, under the
jaw) including D, D = the part of A within ~12 mm of the rest. The regression targets are
the fitted face on D and a reference back head on B (the head model's mean: the paper keeps
B at a reference shape so accessories such as hair fit every head), weighted by
``back_weight``. The default 0 fits D alone: on held-out heads and captures it is closer to
the truth on B and C and the join creases less than with the reference (docs/head.md).

The regressed shape matches the face on D only in the least-squares sense, so A and C \\ D
would meet with a small step. The residual on D is carried into C \\ D by a biharmonic
extension (zero on B): both the position and the slope of the offset match at the border,
so the join has neither a step nor a crease, and A is kept exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from ..geometry import triangle_normals
from ..model.package import MorphableModel
if TYPE_CHECKING:                      # model -> templates -> textures -> complete
    from .model import HeadModel


@dataclass
class Completion:
    """vertices: (N, 3) completed head; coefficients: (K,) head-model coefficients;
    fit_rms_mm: regressed shape vs targets on D and on B (RMS, mm)."""

    vertices: np.ndarray
    coefficients: np.ndarray
    fit_rms_mm: dict[str, float]


def graph_laplacian(triangles: np.ndarray, n: int) -> sparse.csr_matrix:
    """Uniform graph Laplacian (n, n): degree on the diagonal, -1 per edge."""
    t = np.asarray(triangles, np.int64)
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0]])
    adj = sparse.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    return (sparse.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()


def regress(head: HeadModel, target: np.ndarray, weights: np.ndarray, ridge: float) -> np.ndarray:
    """Coefficients (K,) minimising sum_i w_i |mean_i + basis_i c - target_i|^2 + ridge |c|^2
    over the head model's vertices (target (M, 3), weights (M,), 0 = unconstrained), with
    distances in millimetres (ridge 1: a 1 mm residual weighs like one std of a mode)."""
    w = np.repeat(np.sqrt(weights), 3) * 1e3
    a = head.basis.reshape(head.n_components, -1).T * w[:, None]           # (3M, K)
    b = (target - head.mean).ravel() * w
    return np.linalg.solve(a.T @ a + ridge * np.eye(head.n_components), a.T @ b)


def biharmonic_extension(laplacian: sparse.csr_matrix, known: np.ndarray, values: np.ndarray,
                         unknown: np.ndarray) -> np.ndarray:
    """Values (len(unknown), C) at ``unknown`` vertices minimising |L x|^2 with x fixed to
    ``values`` (len(known), C) at ``known`` (L restricted to known u unknown)."""
    sub = np.concatenate([unknown, known])
    lap = laplacian[sub][:, sub]
    q = (lap.T @ lap).tocsc()
    nu = len(unknown)
    return splu(q[:nu, :nu].tocsc()).solve(-(q[:nu, nu:] @ values))


def complete(model: MorphableModel, head: HeadModel, face: np.ndarray, ridge: float = 3.0,
             back_weight: float = 0.0) -> Completion:
    """Complete the fitted head ``face`` (N, 3) model coordinates: B u C from the head model
    regressed on B u D, A kept, the D residual extended biharmonically over C \\ D."""
    r = model.regions
    idx = head.vertices
    in_b = r["back_head_B"][idx] > 0
    in_d = r["overlap_D"][idx] > 0
    target = np.where(in_b[:, None], head.mean, face[idx])
    weights = np.where(in_b, back_weight, np.where(in_d, 1.0, 0.0))
    coeffs = regress(head, target, weights, ridge)
    shape = head.mean + np.tensordot(coeffs, head.basis, axes=1)            # (M, 3) on B u C
    residual = face[idx] - shape
    rms = lambda m: float(np.sqrt((residual[m] ** 2).sum(1).mean()) * 1e3) if m.any() else 0.0  # noqa: E731
    fit = {"D": rms(in_d), "B": float(np.sqrt(((shape[in_b] - head.mean[in_b]) ** 2).sum(1).mean()) * 1e3)}

    out = np.asarray(face, np.float64).copy()
    rest = ~in_b & ~in_d                                                     # C \ D
    lap = graph_laplacian(model.triangles, model.n_vertices)
    known = np.concatenate([idx[in_d], idx[in_b]])
    values = np.concatenate([residual[in_d], np.zeros((in_b.sum(), 3))])
    offset = biharmonic_extension(lap, known, values, idx[rest])
    out[idx[rest]] = shape[rest] + offset
    out[idx[in_b]] = shape[in_b]
    return Completion(vertices=out, coefficients=coeffs, fit_rms_mm=fit)


def seam_angle_deg(model: MorphableModel, vertices: np.ndarray) -> float:
    """Largest dihedral angle (deg) between adjacent skin triangles across the A / (C \\ D)
    border: over every edge of a triangle that has corners both in A and in C \\ D."""
    r = model.regions
    in_a = r["face_A"] > 0
    outer = (r["intermediate_C"] > 0) & ~in_a
    skin = np.isin(model.triangle_part, [model.part_names.index("face"), model.part_names.index("head_neck")])
    t = model.triangles[skin]
    border = in_a[t].any(1) & outer[t].any(1)
    n, _ = triangle_normals(vertices, t)
    # edges -> the two triangles sharing them
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(t)), 3)
    key = e[:, 0] * model.n_vertices + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner = key[order], owner[order]
    pair = np.flatnonzero(key[1:] == key[:-1])
    f0, f1 = owner[pair], owner[pair + 1]
    near = border[f0] | border[f1]
    cos = np.clip((n[f0[near]] * n[f1[near]]).sum(1), -1, 1)
    return float(np.degrees(np.arccos(cos)).max()) if len(cos) else 0.0
