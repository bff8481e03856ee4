"""Eyes and teeth (paper, "Accessories"): ICT's template parts placed and scaled from
reference points of the completed head, then checked against the skin.

Eyeballs: a uniform scale and translation from the mean head's lid margin (the face
vertices on the eye opening's rim, with the eye corners and lid landmarks) to the fitted
head's, applied to the mean eyeball (the rim is nearly planar: a rotation fitted to it
tilts the eyeball); then moved
back along its optical axis until no eyeball vertex lies in front of the lids at neutral or
at full eyeBlink (the model's eyeBlink_L/R offsets). The lacrimal, eye-blend and
eye-occlusion parts are lid geometry (eyeBlink moves them with the lids), so they stay where
the fitted identity puts them.

Teeth: ICT's teeth and gums_tongue split into an upper set (fixed to the skull) and a lower
set (teeth, lower gums and tongue: what jawOpen moves); the upper one is placed from points
near the nose, the lower one from the chin. gums_tongue is one connected mesh, so each vertex
blends the two transforms by its jaw weight (its jawOpen displacement over the largest).
The jaw pivot is the point the lower set rotates about under jawOpen, fitted on the mean
head and carried by the lower transform.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import NearestPoints
from ..model.package import MorphableModel
from ..render.zbuffer import rasterize

# Multi-PIE landmark indices (0-based) of the reference points
EYE_POINTS = {"right": [36, 37, 38, 39, 40, 41], "left": [42, 43, 44, 45, 46, 47]}
UPPER_TEETH_POINTS = [27, 28, 29, 30, 31, 32, 33, 34, 35, 48, 54]     # nose bridge, nose base, mouth corners
LOWER_TEETH_POINTS = [5, 6, 7, 8, 9, 10, 11, 57, 48, 54]              # chin contour, lower lip, mouth corners
EYE_CLEARANCE_M = 0.0001      # move eyeballs back until they clear the lids by this much
TEETH_STEP_M = 0.00025        # teeth move back in these steps until none is outside the lips


def similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 similarity (Umeyama) mapping points src (P, 3) onto dst (P, 3) in least squares."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, s, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = float(np.trace(np.diag(s) @ d) / (a ** 2).sum(1).mean())
    t = np.eye(4)
    t[:3, :3] = scale * r
    t[:3, 3] = md - scale * r @ ms
    return t


def scale_translation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """4x4 uniform scale + translation (no rotation) mapping src (P, 3) onto dst (P, 3) in
    least squares: for reference points that are nearly coplanar, where a rotation is
    poorly determined."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    scale = float((a * b).sum() / (a ** 2).sum())
    t = np.eye(4)
    t[:3, :3] *= scale
    t[:3, 3] = md - scale * ms
    return t


def lid_margin(model: MorphableModel, side: str) -> np.ndarray:
    """Ids of the face vertices on the eye opening's rim (those sharing a triangle with the
    eye socket), plus the eye's six Multi-PIE landmarks."""
    socket = np.zeros(model.n_vertices, bool)
    socket[np.asarray(model.vertex_sets[f"eye_socket_{side}"])] = True
    face = np.zeros(model.n_vertices, bool)
    face[np.asarray(model.vertex_sets["face"])] = True
    t = model.triangles[socket[model.triangles].any(1)]
    rim = np.unique(t[face[t]])
    return np.union1d(rim, np.asarray(model.vertex_sets["landmarks68"])[EYE_POINTS[side]])


def apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, np.float64) @ t[:3, :3].T + t[:3, 3]


def outside_depth(origin: np.ndarray, axis: np.ndarray, points: np.ndarray, vertices: np.ndarray,
                  triangles: np.ndarray, half_angle_deg: float = 75.0, resolution: int = 256) -> np.ndarray:
    """(P,) how far (m) each point lies beyond the skin seen from ``origin``: along the ray
    from origin through the point, its depth behind the nearest crossing of a triangle that
    faces away from the origin (the outer skin, which the ray leaves through; 0 where there is
    none before the point). Points more than ``half_angle_deg`` from ``axis`` count 0.

    Only outward-facing crossings count: the skin folds in at the lid margins and lips, and
    a part that crosses that inner surface stays hidden inside the tissue (ICT's eyeballs do
    so by design, by up to 1.3 mm on the mean head, under the occlusion shell); one that
    crosses the outer skin shows through it.

    All rays share one origin, so a gnomonic projection about ``axis`` (which keeps straight
    lines straight) turns the test into one z-buffer rasterisation of the triangles
    (``render.zbuffer``) and a lookup per point: z along the axis grows linearly with the
    distance along each ray, so the nearest z is the nearest crossing."""
    axis = axis / np.linalg.norm(axis)
    e1 = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    extent = np.tan(np.radians(half_angle_deg))
    scale = (resolution - 1) / (2 * extent)

    def project(p):
        q = np.asarray(p, np.float64) - origin
        z = q @ axis
        zs = np.where(z > 1e-9, z, np.nan)
        return np.stack([(q @ e1 / zs + extent) * scale, (q @ e2 / zs + extent) * scale], axis=-1), z

    out = np.zeros(len(points))
    v = np.asarray(vertices, np.float64)
    n = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    triangles = triangles[(n * (v[triangles].mean(1) - origin)).sum(1) > 0]
    used = np.unique(triangles)
    if not len(used):
        return out
    xy, z = project(vertices[used])
    remap = np.full(len(vertices), -1)
    remap[used] = np.arange(len(used))
    tri = remap[triangles]
    ok = (z[tri] > 1e-9).all(1)
    frags = rasterize(np.nan_to_num(xy, nan=-1e6), tri[ok], resolution, resolution, depth=np.maximum(z, 1e-12))
    pxy, pz = project(points)
    inside = (pz > 0) & np.all((pxy >= 0) & (pxy <= resolution - 1), axis=1)
    col, row = np.round(pxy[inside]).astype(int).T
    surface = frags.depth[row, col].astype(np.float64)
    behind = (surface > 0) & (pz[inside] > surface)
    # depth beyond the crossing, measured along the ray
    dist = np.linalg.norm(points[inside] - origin, axis=1)
    out[np.flatnonzero(inside)] = np.where(behind, dist * (1 - surface / np.maximum(pz[inside], 1e-12)), 0.0)
    return out


def skin_triangles(model: MorphableModel, near: np.ndarray, radius: float, vertices: np.ndarray) -> np.ndarray:
    """Face-part triangles (F', 3) with every corner within ``radius`` of ``near`` (3,)."""
    t = model.triangles[model.triangle_part == model.part_names.index("face")]
    close = np.linalg.norm(vertices - near, axis=1) < radius
    return t[close[t].all(1)]


def _expression(model: MorphableModel, name: str) -> np.ndarray:
    return np.asarray(model.expressions[model.expression_names.index(name)], np.float64)


@dataclass
class Eye:
    """centre (3,), radius_m, transform (4, 4) mean eyeball -> placed, penetration_mm
    {neutral, blink}: worst depth of an eyeball vertex in front of the lids."""

    centre: np.ndarray
    radius_m: float
    transform: np.ndarray
    penetration_mm: dict[str, float]


def eyeball_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere (centre (3,), radius) through points (P, 3)."""
    a = np.c_[2 * points, np.ones(len(points))]
    sol = np.linalg.lstsq(a, (points ** 2).sum(1), rcond=None)[0]
    return sol[:3], float(np.sqrt(sol[3] + sol[:3] @ sol[:3]))


def place_eye(model: MorphableModel, head: np.ndarray, side: str, max_steps: int = 40) -> tuple[np.ndarray, Eye]:
    """Placed eyeball vertices (M, 3) (ids model.vertex_sets[f'eyeball_{side}']) and the Eye."""
    ref = lid_margin(model, side)
    t = scale_translation(model.mean[ref].astype(np.float64), head[ref])
    idx = np.asarray(model.vertex_sets[f"eyeball_{side}"])
    placed = apply(t, model.mean[idx])
    centre, radius = eyeball_sphere(placed)
    axis = t[:3, :3] @ np.array([0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    blink = head + _expression(model, f"eyeBlink_{'L' if side == 'left' else 'R'}")
    lids = {k: (v, skin_triangles(model, centre, radius + 0.006, v)) for k, v in (("neutral", head), ("blink", blink))}

    def depth(shift: float) -> dict[str, float]:
        p, c = placed - shift * axis, centre - shift * axis
        return {k: float(outside_depth(c, axis, p, v, tri).max()) if len(tri) else 0.0 for k, (v, tri) in lids.items()}

    shift = 0.0
    worst = depth(shift)
    for _ in range(max_steps):                       # each step removes the worst depth seen
        if max(worst.values()) <= 0:
            break
        shift += max(worst.values()) + EYE_CLEARANCE_M
        worst = depth(shift)
    back = np.eye(4)
    back[:3, 3] = -shift * axis
    t = back @ t
    return placed - shift * axis, Eye(centre=centre - shift * axis, radius_m=radius, transform=t,
                                      penetration_mm={k: v * 1e3 for k, v in worst.items()})


@dataclass
class Teeth:
    """upper, lower: (4, 4) transforms of the mean head's upper / lower set; pivot (3,) the
    jaw's rotation centre (completed head's coordinates); setback_mm: how far both were moved
    back to stay inside the lips; outside: teeth vertices still beyond the closed lips."""

    upper: np.ndarray
    lower: np.ndarray
    pivot: np.ndarray
    setback_mm: float
    outside: int
    jaw_weight: np.ndarray          # (N,) 0 = skull, 1 = jaw, on teeth and gums_tongue


def jaw_weights(model: MorphableModel) -> np.ndarray:
    """(N,) in [0, 1]: jawOpen displacement over its largest on teeth and gums_tongue (0 elsewhere)."""
    idx = np.concatenate([model.vertex_sets["teeth"], model.vertex_sets["gums_tongue"]])
    d = np.linalg.norm(_expression(model, "jawOpen")[idx], axis=1)
    w = np.zeros(model.n_vertices)
    w[idx] = np.clip(d / d.max() * 1.25, 0, 1)       # the front of the jaw moves most; its back is still jaw
    w[np.asarray(model.vertex_sets["teeth"])] = np.round(w[np.asarray(model.vertex_sets["teeth"])])  # teeth are rigid
    return w


def jaw_pivot(model: MorphableModel, weight: np.ndarray) -> np.ndarray:
    """Rotation centre (3,) of the lower teeth under jawOpen on the mean head: the point of
    the rotation axis (rigid fit of the teeth's motion) nearest the teeth's centroid."""
    idx = np.flatnonzero(weight[model.vertex_sets["teeth"]] > 0.5)
    idx = np.asarray(model.vertex_sets["teeth"])[idx]
    a = model.mean[idx].astype(np.float64)
    b = a + _expression(model, "jawOpen")[idx]
    t = similarity(a, b)
    r = t[:3, :3] / np.cbrt(np.linalg.det(t[:3, :3]))
    # points x with r x + t = x form the axis; least squares plus a pull to the centroid
    m = np.vstack([r - np.eye(3), 1e-3 * np.eye(3)])
    rhs = np.concatenate([-t[:3, 3], 1e-3 * a.mean(0)])
    return np.linalg.lstsq(m, rhs, rcond=None)[0]


TONGUE_MIN_MM = 4.0          # lower gums_tongue vertices this far from every lower tooth: tongue


def mouth_sets(model: MorphableModel, weight: np.ndarray) -> dict[str, np.ndarray]:
    """Vertex ids (sorted) of 'upper' (skull: upper teeth and gums), 'lower' (jaw: lower
    teeth, lower gums, tongue) and 'tongue' (lower gums_tongue vertices more than
    TONGUE_MIN_MM from every lower tooth: the gums hug the teeth, the tongue lies inside
    the arch) among teeth and gums_tongue."""
    idx = np.concatenate([model.vertex_sets["teeth"], model.vertex_sets["gums_tongue"]])
    lower = idx[weight[idx] > 0.5]
    teeth = np.asarray(model.vertex_sets["teeth"])
    lower_teeth = model.mean[teeth[weight[teeth] > 0.5]].astype(np.float64)
    gums = np.asarray(model.vertex_sets["gums_tongue"])
    gums = gums[weight[gums] > 0.5]
    # OpenCV's exact k-d tree (cKDTree's partners): complete-head then imports no scipy.spatial
    d, _ = NearestPoints(lower_teeth).query(model.mean[gums].astype(np.float64))
    return {"upper": np.sort(idx[weight[idx] <= 0.5]), "lower": np.sort(lower),
            "tongue": np.sort(gums[d > TONGUE_MIN_MM * 1e-3])}


def place_teeth(model: MorphableModel, head: np.ndarray, max_mm: float = 6.0) -> tuple[np.ndarray, Teeth]:
    """The head with teeth and gums_tongue placed (N, 3), and the Teeth record."""
    lm = np.asarray(model.vertex_sets["landmarks68"])
    mean = model.mean.astype(np.float64)
    upper = similarity(mean[lm[UPPER_TEETH_POINTS]], head[lm[UPPER_TEETH_POINTS]])
    lower = similarity(mean[lm[LOWER_TEETH_POINTS]], head[lm[LOWER_TEETH_POINTS]])
    w = jaw_weights(model)
    idx = np.concatenate([model.vertex_sets["teeth"], model.vertex_sets["gums_tongue"]])
    placed = (1 - w[idx, None]) * apply(upper, mean[idx]) + w[idx, None] * apply(lower, mean[idx])
    teeth = np.asarray(model.vertex_sets["teeth"])
    n_teeth = len(teeth)
    origin = placed[:n_teeth].mean(0)                # inside the dental arch
    lips = skin_triangles(model, origin, 0.06, head)
    back = np.array([0.0, 0.0, -1.0])
    setback, outside = 0.0, 0
    while True:
        outside = int((outside_depth(origin, -back, placed[:n_teeth] + setback * back, head, lips) > 0).sum())
        if outside == 0 or setback >= max_mm * 1e-3:
            break
        setback += TEETH_STEP_M
    out = head.copy()
    out[idx] = placed + setback * back
    shift = np.eye(4)
    shift[:3, 3] = setback * back
    upper, lower = shift @ upper, shift @ lower
    pivot = apply(lower, jaw_pivot(model, w)[None])[0]
    return out, Teeth(upper=upper, lower=lower, pivot=pivot, setback_mm=setback * 1e3, outside=outside, jaw_weight=w)
