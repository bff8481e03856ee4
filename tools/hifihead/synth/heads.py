"""Synthetic head shapes: a random ICT identity plus local detail the linear model cannot make.

The generator is handed one subject's random stream (``population`` derives it from
``np.random.default_rng([seed, index])``), so a subject does not depend on the others.

Shape = mean + sum_k c_k identity[k] + detail, neutral expression, c_k ~ N(0, 1) for all 100
modes. The detail is a displacement along the identity shape's vertex normals averaged over
6 mm (so nostrils and lips move with their outside and cannot fold through themselves), one
smooth field per region (nose, mouth, eyes, cheeks, jaw): each the region's weight times a
sum of 3-6 random Gaussian bumps (sigma 5-20 mm, amplitude in proportion to sigma), scaled
to a target RMS of 1-2.5 mm over the region's core (weight > 0.5), or less where that would
exceed 5 mm or a slope of 0.4. Measured over subjects 0-49 of seed 0: region RMS 0.4-2.7 mm
(mean 1.2), peak 3.2-5 mm; 0.5-0.95 mm RMS of it (34-57 % of its energy) lies outside the
identity span over the narrow face (``basis_residual``).

Every field is exactly zero outside the narrow face (ICT face_A) and on the parts that are not
attached to the skin (eyeballs, lashes, teeth, gums), fading in over 10 mm from the face_A
border and 2-10 mm from those parts, so the detail makes no seam and pushes no eyelid
through an eyeball. The right eye and cheek fields are mirrored from the left ones with jittered
bumps: roughly, never exactly, symmetric.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..geometry import vertex_normals
from ..model.package import MorphableModel
from ..model.topology import smooth_falloff

if TYPE_CHECKING:      # scipy is imported where it is used: the stages that read part lists need none
    from scipy import sparse

DETAIL_REGIONS = ("nose", "mouth", "eye_left", "eye_right", "cheek_left", "cheek_right", "jaw")
# region -> its mirror image; the first of each pair is drawn, the second mirrored from it
MIRRORED = {"eye_right": "eye_left", "cheek_right": "cheek_left"}
# parts that float in front of / behind the skin without sharing vertices with it
DETACHED_PARTS = ("eyeball_left", "eyeball_right", "teeth", "gums_tongue", "eyelashes_left",
                  "eyelashes_right", "eye_occlusion_left", "eye_occlusion_right",
                  "eye_blend_left", "eye_blend_right", "lacrimal_left", "lacrimal_right")


@dataclass(frozen=True)
class DetailSpec:
    """Distribution of the per-region detail fields (lengths in millimetres)."""

    bumps: tuple[int, int] = (3, 6)            # bumps per region, inclusive range
    sigma_mm: tuple[float, float] = (5.0, 20.0)
    rms_mm: tuple[float, float] = (1.0, 2.5)   # target RMS over the region's core
    max_mm: float = 5.0                        # cap on |displacement| of one region's field
    max_slope: float = 0.4                     # cap on its gradient (mm per mm along the skin)
    border_mm: float = 10.0                    # fade-in width from the face_A border
    clearance_mm: tuple[float, float] = (2.0, 10.0)  # zero / full weight distance to detached parts
    normal_smoothing_mm: float = 6.0           # displacement direction: normals averaged this wide
    mirror_jitter: float = 0.25                # relative amplitude jitter of mirrored bumps


@dataclass
class HeadShape:
    """One subject's shape. vertices, detail: (N, 3) metres; identity: (K,) coefficients;
    fields: region -> (N,) signed displacement along the normals, metres; bumps: region ->
    list of {vertex, sigma_mm, amplitude_m}; stats: per-region and overall numbers in mm."""

    vertices: np.ndarray
    identity: np.ndarray
    detail: np.ndarray
    fields: dict[str, np.ndarray]
    bumps: dict[str, list[dict]]
    stats: dict


def part_vertices(model: MorphableModel, names: tuple[str, ...] | list[str]) -> np.ndarray:
    """Sorted unique vertex indices of the triangles of the named parts."""
    ids = [model.part_names.index(n) for n in names if n in model.part_names]
    return np.unique(model.triangles[np.isin(model.triangle_part, ids)])


def _distance_to(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(targets) == 0:
        return np.full(len(points), np.inf)
    return cKDTree(targets).query(points)[0]


def _polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (M,) of points (M, 3) to a polyline (P, 3)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    ap = points[:, None] - a[None]
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(ap - t[..., None] * ab[None], axis=-1).min(axis=1)


_CACHE: dict[tuple, tuple[MorphableModel, object]] = {}


def per_model_cache(model: MorphableModel, key: tuple, make):
    """``make()`` computed once per (model object, key), for the latest model only (models
    are unhashable dataclasses; a process works with one model at a time)."""
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not model:
        for k in [k for k, (m, _) in _CACHE.items() if m is not model]:
            del _CACHE[k]
        hit = (model, make())
        _CACHE[key] = hit
    return hit[1]


def detail_region_weights(model: MorphableModel, spec: DetailSpec = DetailSpec()) -> dict[str, np.ndarray]:
    """Per-vertex weights (N,) float64 in [0, 1] of the detail regions (cached per model)."""
    return per_model_cache(model, ("detail_regions", spec), lambda: _region_weights(model, spec))


def _region_weights(model: MorphableModel, spec: DetailSpec) -> dict[str, np.ndarray]:
    mean = model.mean.astype(np.float64)
    face = model.regions["face_A"] > 0.5
    # zero on and outside the face_A border, smoothly 1 further in
    border = _distance_to(mean, mean[~face])
    interior = np.where(face, 1.0 - smooth_falloff(border, 0.0, spec.border_mm * 1e-3), 0.0)
    lo, hi = (c * 1e-3 for c in spec.clearance_mm)
    gap = _distance_to(mean, mean[part_vertices(model, DETACHED_PARTS)])
    clearance = np.clip((gap - lo) / (hi - lo), 0, 1)
    clearance = clearance * clearance * (3 - 2 * clearance)
    envelope = interior * clearance

    lm = model.landmarks().astype(np.float64)
    w = {k: model.regions[k].astype(np.float64) for k in ("nose", "mouth", "eye_left", "eye_right")}
    inner = np.maximum.reduce([w["nose"], w["mouth"], w["eye_left"], w["eye_right"]])
    # cheeks: around the middle of under-eye, nose wing, mouth corner and jaw landmarks
    # (the landmarks' mean lies inside the head: take the skin vertex nearest to it)
    from scipy.spatial import cKDTree

    skin = np.flatnonzero(face)
    for side, idx in (("cheek_left", [46, 35, 54, 13, 14]), ("cheek_right", [41, 31, 48, 3, 2])):
        centre = mean[skin[cKDTree(mean[skin]).query(lm[idx].mean(axis=0))[1]]]
        d = np.linalg.norm(mean - centre, axis=1)
        w[side] = smooth_falloff(d, 0.02, 0.02).astype(np.float64) * (1 - inner)
    # jaw: along the lower jawline and chin (Multi-PIE 3-13)
    d = _polyline_distance(mean, lm[3:14])
    w["jaw"] = smooth_falloff(d, 0.01, 0.015).astype(np.float64) * (1 - w["mouth"])
    return {k: w[k] * envelope for k in DETAIL_REGIONS}


def _gaussian_field(points: np.ndarray, centres: np.ndarray, sigmas: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """sum_b amps_b exp(-|p - c_b|^2 / (2 sigma_b^2)) at points (M, 3) -> (M,)."""
    d2 = ((points[:, None, :] - centres[None]) ** 2).sum(-1)
    return (amps[None] * np.exp(-d2 / (2 * sigmas[None] ** 2))).sum(axis=1)


def _edges(model: MorphableModel) -> tuple[np.ndarray, np.ndarray]:
    """Unique mesh edges (E, 2) and their mean-shape lengths (E,) in metres."""
    def make():
        t = model.triangles
        e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        e = np.unique(e, axis=0)
        length = np.linalg.norm(model.mean[e[:, 0]] - model.mean[e[:, 1]], axis=1).astype(np.float64)
        keep = length > 1e-5
        return e[keep], length[keep]
    return per_model_cache(model, ("edges",), make)


def _scale_field(model: MorphableModel, f: np.ndarray, core: np.ndarray, rms_m: float,
                 spec: DetailSpec) -> float:
    """Scale factor giving ``f`` an RMS of ``rms_m`` over ``core``, capped so that |f| stays
    under spec.max_mm and its slope along mesh edges under spec.max_slope."""
    rms = np.sqrt(np.mean(f[core] ** 2)) if core.any() else 0.0
    if rms <= 0:
        return 0.0
    edges, length = _edges(model)
    slope = np.abs(f[edges[:, 0]] - f[edges[:, 1]]) / length
    return min(rms_m / rms, spec.max_mm * 1e-3 / max(np.abs(f).max(), 1e-12),
               spec.max_slope / max(slope.max(), 1e-12))


def smoothing_matrix(model: MorphableModel, sigma_mm: float) -> sparse.csr_matrix:
    """Row-normalised Gaussian averaging (N, N) over vertices within 2.5 sigma (mean shape):
    averaged normals turn the nostrils' and lips' inner surfaces with the outside, so a
    displacement along them cannot fold a thin part through itself."""
    from scipy import sparse
    from scipy.spatial import cKDTree

    def make():
        face = np.flatnonzero(model.regions["face_A"] > 0.5)
        tree = cKDTree(model.mean[face])
        d = tree.sparse_distance_matrix(tree, 2.5 * sigma_mm * 1e-3, output_type="coo_matrix")
        w = np.exp(-0.5 * (d.data / (sigma_mm * 1e-3)) ** 2)
        w = np.concatenate([w, np.ones(len(face))])                  # the diagonal (distance 0 is dropped)
        rows = np.concatenate([face[d.row], face])
        cols = np.concatenate([face[d.col], face])
        n = model.n_vertices
        m = sparse.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
        m = m + sparse.diags((np.asarray(m.sum(axis=1)).ravel() == 0).astype(np.float64))
        return sparse.diags(1.0 / np.asarray(m.sum(axis=1)).ravel()) @ m
    return per_model_cache(model, ("smoothing", sigma_mm), make)


def displacement_directions(model: MorphableModel, vertices: np.ndarray, spec: DetailSpec = DetailSpec()) -> np.ndarray:
    """Unit directions (N, 3) of the detail displacement: the shape's vertex normals
    averaged over spec.normal_smoothing_mm."""
    n = smoothing_matrix(model, spec.normal_smoothing_mm) @ vertex_normals(vertices, model.triangles)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def draw_detail(model: MorphableModel, rng: np.random.Generator, spec: DetailSpec = DetailSpec()
                ) -> tuple[dict[str, np.ndarray], dict[str, list[dict]]]:
    """Random per-region displacement fields (region -> (N,) metres along the normals) and
    the bumps that made them (region -> [{vertex, sigma_mm, amplitude_m}], amplitude after
    the region's scaling)."""
    weights = detail_region_weights(model, spec)
    mean = model.mean.astype(np.float64)
    fields: dict[str, np.ndarray] = {}
    bumps: dict[str, list[dict]] = {}
    drawn: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
    for region in DETAIL_REGIONS:
        w = weights[region]
        core = w > 0.5
        if region in MIRRORED:
            # mirror the partner's bumps, jittering amplitude, width and target RMS
            vtx, sig, amp, rms = drawn[MIRRORED[region]]
            vtx = model.symmetry[vtx]
            amp = amp * (1 + spec.mirror_jitter * rng.standard_normal(len(amp)))
            sig = sig * np.exp(0.1 * rng.standard_normal(len(sig)))
            rms = rms * np.exp(0.15 * rng.standard_normal())
        else:
            n = int(rng.integers(spec.bumps[0], spec.bumps[1] + 1))
            p = w * core
            vtx = rng.choice(len(w), size=n, p=p / p.sum())
            sig = rng.uniform(*spec.sigma_mm, size=n) * 1e-3
            # narrow bumps are shallow: amplitude in proportion to width keeps slopes alike
            amp = rng.standard_normal(n) * sig / (spec.sigma_mm[1] * 1e-3)
            rms = rng.uniform(*spec.rms_mm) * 1e-3
        drawn[region] = (vtx, sig, amp, rms)
        support = np.flatnonzero(w > 0)
        f = np.zeros(len(mean))
        f[support] = w[support] * _gaussian_field(mean[support], mean[vtx], sig, amp)
        s = _scale_field(model, f, core, rms, spec)
        fields[region] = f * s
        bumps[region] = [{"vertex": int(v), "sigma_mm": float(g * 1e3), "amplitude_m": float(a * s)}
                         for v, g, a in zip(vtx, sig, amp)]
    return fields, bumps


def _face_basis(model: MorphableModel) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(face_A vertex indices (M,), identity basis there (3M, K), Cholesky factor of its Gram
    matrix): the normal equations are fast and well conditioned for PCA modes."""
    from scipy import linalg

    def make():
        face = np.flatnonzero(model.regions["face_A"] > 0.5)
        a = np.asarray(model.identity[:, face], np.float64).reshape(len(model.identity), -1).T
        return face, a, linalg.cho_factor(a.T @ a)
    return per_model_cache(model, ("face_basis",), make)


def basis_residual(model: MorphableModel, displacement: np.ndarray) -> np.ndarray:
    """The part (N, 3) of a displacement that no identity combination can represent, where an
    RGB-D fit sees it: the least-squares residual d - B (B^T B)^-1 B^T d over the narrow face
    (face_A, metres; 0 elsewhere, where the basis is left free)."""
    from scipy import linalg

    face, a, cho = _face_basis(model)
    d = np.asarray(displacement, np.float64)[face].reshape(-1)
    out = np.zeros((model.n_vertices, 3))
    out[face] = (d - a @ linalg.cho_solve(cho, a.T @ d)).reshape(-1, 3)
    return out


def _mm_stats(x: np.ndarray) -> dict[str, float]:
    return {"rms_mm": float(np.sqrt(np.mean(x ** 2)) * 1e3) if len(x) else 0.0,
            "max_mm": float(np.abs(x).max() * 1e3) if len(x) else 0.0}


def make_head(model: MorphableModel, rng: np.random.Generator, spec: DetailSpec = DetailSpec(),
              n_identity: int | None = None) -> HeadShape:
    """Draw one head: identity coefficients (all modes unless ``n_identity``), then detail."""
    k = len(model.identity) if n_identity is None else n_identity
    coeffs = rng.standard_normal(k)
    base = model.shape(coeffs)
    normals = displacement_directions(model, base, spec)
    fields, bumps = draw_detail(model, rng, spec)
    height = np.sum(list(fields.values()), axis=0)
    detail = height[:, None] * normals

    weights = detail_region_weights(model, spec)
    support = np.abs(height) > 1e-4                   # where the detail exceeds 0.1 mm
    residual = basis_residual(model, detail)
    res_norm = np.linalg.norm(residual, axis=1)
    stats = {
        "regions": {r: _mm_stats(fields[r][weights[r] > 0.5]) for r in DETAIL_REGIONS},
        "detail": _mm_stats(height[support]),
        "outside_face_max_mm": float(np.abs(height[model.regions["face_A"] < 0.5]).max(initial=0) * 1e3),
        "unrepresentable": {
            "rms_mm": float(np.sqrt(np.mean(res_norm[support] ** 2)) * 1e3) if support.any() else 0.0,
            "max_mm": float(res_norm.max() * 1e3),
            "energy_fraction": float((residual ** 2).sum() / max((detail ** 2).sum(), 1e-30)),
        },
    }
    return HeadShape(vertices=base + detail, identity=coeffs, detail=detail, fields=fields,
                     bumps=bumps, stats=stats)
