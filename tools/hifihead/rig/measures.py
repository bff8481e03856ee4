"""Measurements of a posed head that decide whether a rig works (lengths in millimetres).

- lid gap: the eyeball seen from the front (a parallel view along -z, sampled on a 0.1 mm
  grid: ``render.zbuffer.orthographic_depth``) past the skin (face and eye socket); the gap
  is the tallest visible column. 0 = the lids hide the eyeball completely.
- lip gap: across the middle 60 % of the mouth's width, in 2 mm columns, the least distance
  from an upper-lip vertex to the lower lip's surface (and back); the gap is the largest
  over columns.
- eye penetration: how deep a lid vertex lies inside the eyeball, and how far an eyeball
  vertex pokes out through the lid (rays from the eyeball's centre: the eyeball is
  star-shaped about it).
- intersections: edges of one triangle set that pass through the other's surface.

Plain numpy (``hifihead.geometry``): each test runs on the (ray or point, triangle) pairs
whose bounding balls overlap, found with scipy's k-d tree, so the stage never imports Open3D.
"""

from __future__ import annotations

import numpy as np

from ..geometry import overlapping_balls, point_triangle_distance, ray_triangle_t, triangle_balls
from ..render.zbuffer import orthographic_depth
from .anatomy import Anatomy

GRID_M = 0.1e-3       # lid-gap ray spacing
COLUMN_M = 2e-3       # lip-gap column width
CHUNK = 500_000       # (ray, triangle) pairs tested at once


def _first_hits(origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                ray: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(R,) the nearest t > 0 at which ray r = origins[r] + t directions[r] meets a triangle,
    over the candidate pairs (ray[k], tri[k]); inf where none is hit."""
    t_min = np.full(len(origins), np.inf)
    corners = vertices[triangles]                       # (F, 3, 3)
    for k in range(0, len(ray), CHUNK):
        r, f = ray[k:k + CHUNK], tri[k:k + CHUNK]
        c = corners[f]
        t = ray_triangle_t(origins[r], directions[r], c[:, 0], c[:, 1], c[:, 2])
        np.minimum.at(t_min, r, t)
    return t_min


def _central_hits(centre: np.ndarray, targets: np.ndarray, vertices: np.ndarray,
                  triangles: np.ndarray) -> np.ndarray:
    """(R,) distance from ``centre`` along the rays towards targets (R, 3) to their first
    triangle, inf where none is hit. Candidate pairs: the ray's direction in the cone from
    the centre that holds the triangle (a cap on the unit sphere; all rays for a triangle
    that spans 90 degrees or more, whose cap would not be convex)."""
    unit = lambda x: x / np.maximum(np.sqrt(np.einsum("ij,ij->i", x, x)), 1e-300)[:, None]  # noqa: E731
    d = unit(targets - centre)
    u = [unit(vertices[triangles[:, k]] - centre) for k in range(3)]      # the corners' directions
    axis = unit(u[0] + u[1] + u[2])
    chord = np.sqrt(np.max([np.einsum("ij,ij->i", x - axis, x - axis) for x in u], axis=0))
    wide = np.flatnonzero(~(chord < 1.4))                # sqrt(2): a 90-degree cap
    narrow = np.flatnonzero(chord < 1.4)
    ray, tri = overlapping_balls(d, np.zeros(len(d)), axis[narrow], chord[narrow] + 1e-9)
    ray = np.r_[ray, np.tile(np.arange(len(d)), len(wide))]
    tri = np.r_[narrow[tri], np.repeat(wide, len(d))]
    return _first_hits(np.broadcast_to(centre, d.shape), d, vertices, triangles, ray, tri)


def _distances(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(P,) distance from each point to the surface of the triangles. Candidates: the
    triangles whose ball reaches within the distance to the nearest corner."""
    from scipy.spatial import cKDTree

    if not len(triangles):
        return np.full(len(points), np.inf)
    used = np.unique(triangles)
    bound = cKDTree(vertices[used]).query(points)[0]
    centre, radius = triangle_balls(vertices, triangles)
    p, f = overlapping_balls(points, bound * (1 + 1e-9), centre, radius)
    out = np.full(len(points), np.inf)
    c = vertices[triangles[f]]
    np.minimum.at(out, p, point_triangle_distance(points[p], c[:, 0], c[:, 1], c[:, 2]))
    return out


def sphere_fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere (centre (3,), radius) through points (P, 3)."""
    p = np.asarray(points, np.float64)
    a = np.c_[2 * p, np.ones(len(p))]
    x = np.linalg.lstsq(a, (p ** 2).sum(1), rcond=None)[0]
    return x[:3], float(np.sqrt(x[3] + x[:3] @ x[:3]))


def sub(triangles: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Triangles whose three corners are all in ``verts``."""
    inside = np.zeros(int(max(triangles.max(), verts.max())) + 1, bool)
    inside[verts] = True
    return triangles[inside[triangles].all(1)]


def lid_gap_mm(v: np.ndarray, anat: Anatomy, eye_triangles: np.ndarray, side: str) -> float:
    """Tallest column (mm) of the eyeball visible from the front through the lids.
    eye_triangles: the eyeball's triangles; v: (N, 3) posed vertices."""
    eb = v[anat.eyeball[side]]
    lo, hi = eb.min(0), eb.max(0)
    xs = np.arange(lo[0], hi[0], GRID_M)
    ys = np.arange(lo[1], hi[1], GRID_M)
    # grid point (i, j) is pixel (i, j); depth = -z, the view along -z
    xy = (v[:, :2] - [xs[0], ys[0]]) / GRID_M
    eye = orthographic_depth(xy, eye_triangles, len(xs), len(ys), -v[:, 2])
    near = np.linalg.norm(v[anat.skin] - eb.mean(0), axis=1) < 0.04
    skin = orthographic_depth(xy, sub(anat.skin_triangles, anat.skin[near]), len(xs), len(ys), -v[:, 2])
    seen = np.isfinite(eye) & ~(skin < eye)
    return float(seen.sum(0).max() * GRID_M * 1e3)


def lip_gap_mm(v: np.ndarray, anat: Anatomy, face_triangles: np.ndarray) -> float:
    """Largest (over 2 mm columns of the mouth's middle 60 %) least distance between the
    lips: from each lip's vertices to the other lip's surface, both ways."""
    cx = v[np.r_[anat.upper_lip, anat.lower_lip], 0].mean()
    half = 0.3 * anat.mouth_width_m
    edges = np.arange(-half, half + 1e-9, COLUMN_M)
    per_col = np.full(len(edges) - 1, np.inf)
    for mine, other in ((anat.upper_lip, anat.lower_lip), (anat.lower_lip, anat.upper_lip)):
        p = v[mine]
        dist = _distances(p, v, sub(face_triangles, other))
        col = np.searchsorted(edges, p[:, 0] - cx) - 1
        keep = (col >= 0) & (col < len(per_col))
        np.minimum.at(per_col, col[keep], dist[keep])
    return float(per_col.max() * 1e3)


def eye_penetration_mm(v: np.ndarray, anat: Anatomy, eye_triangles: np.ndarray, side: str,
                       centre: np.ndarray) -> float:
    """Deepest visible-lid vertex inside the eyeball (mm), 0 when none is."""
    lid = anat.visible_lid[side]
    dist = np.linalg.norm(v[lid] - centre, axis=1)
    t = _central_hits(centre, v[lid], v, eye_triangles)
    depth = np.where(np.isfinite(t), t - dist, 0.0)
    return float(max(depth.max(), 0.0) * 1e3)


def eyeball_outside_mm(v: np.ndarray, anat: Anatomy, lid_triangles: np.ndarray, side: str,
                       centre: np.ndarray) -> float:
    """Furthest an eyeball vertex pokes out through the visible lid (mm), 0 when none does."""
    eb = v[anat.eyeball[side]]
    dist = np.linalg.norm(eb - centre, axis=1)
    t = _central_hits(centre, eb, v, lid_triangles)
    out = np.where(np.isfinite(t), dist - t, 0.0)
    return float(max(out.max(), 0.0) * 1e3)


def _edges(triangles: np.ndarray) -> np.ndarray:
    """(E, 2) the triangles' edges, each once, lower vertex first (sorted)."""
    e = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0].astype(np.int64) * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _crossing_edges(v: np.ndarray, edges: np.ndarray, triangles: np.ndarray) -> int:
    """Edges (E, 2) whose first hit on the triangles, cast from the first end towards the
    second, lies strictly between the ends."""
    p, q = v[edges[:, 0]], v[edges[:, 1]]
    centre, radius = triangle_balls(v, triangles)
    e, f = overlapping_balls(0.5 * (p + q), (0.5 + 1e-9) * np.linalg.norm(q - p, axis=1), centre, radius)
    t = _first_hits(p, q - p, v, triangles, e, f)     # t in edge lengths
    # a hit at an end point is a shared corner or a touch, not a crossing
    return int(((t > 1e-3) & (t < 1 - 1e-3)).sum())


def intersections(v: np.ndarray, tri_a: np.ndarray, tri_b: np.ndarray) -> int:
    """Edges of either triangle set that pass through the other set's surface (0 = the two
    do not cross)."""
    if not len(tri_a) or not len(tri_b):
        return 0
    return _crossing_edges(v, _edges(tri_a), tri_b) + _crossing_edges(v, _edges(tri_b), tri_a)
