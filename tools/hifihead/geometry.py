"""Mesh geometry shared by every stage: triangle and vertex normals; ray-triangle hits,
point-triangle distances and the overlapping bounding balls that pick which pairs to test
(plain numpy, row-wise over pairs; scipy's k-d tree for the balls, imported when used), and
nearest points by OpenCV's exact k-d tree."""

from __future__ import annotations

import numpy as np


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F, 3) by winding order and areas (F,) of the triangles."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    return n / np.maximum(norm, 1e-30)[:, None], 0.5 * norm


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3); isolated vertices get (0, 0, 0)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    a, b, c = (v.T[:, t[:, k]] for k in range(3))                     # (3, F): Cols of each corner
    n = _cross(_sub(b, a), _sub(c, a))                                # length = 2 * area
    # the corners' sums in np.add.at's order (corner 0 of every triangle, then 1, then 2) by
    # one bincount per axis: the same values, ~3x faster on a depth map's mesh
    corners = t.T.ravel()
    acc = np.stack([np.bincount(corners, np.tile(axis, 3), minlength=len(v)) for axis in n], axis=1)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-30)


# The pair functions work on coordinate columns (tuples of three (M,) arrays): several times
# faster than np.cross / einsum over (M, 3) rows (measured on 10k pairs: 0.64 ms for one
# np.cross, 0.05 ms by columns).
Cols = tuple[np.ndarray, np.ndarray, np.ndarray]


def _cols(x: np.ndarray) -> Cols:
    x = np.asarray(x, np.float64)
    return x[:, 0], x[:, 1], x[:, 2]


def _sub(a: Cols, b: Cols) -> Cols:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def _dot(a: Cols, b: Cols) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Cols, b: Cols) -> Cols:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def ray_triangle_t(origins: np.ndarray, directions: np.ndarray, a: np.ndarray, b: np.ndarray,
                   c: np.ndarray) -> np.ndarray:
    """Möller-Trumbore, row by row: (M,) the t > 0 at which origins + t directions (M, 3)
    meets triangle (a, b, c) (each (M, 3)), inf where it misses or runs parallel. Both sides
    of a triangle count; a hit on an edge or corner counts."""
    o, d, a, b, c = (_cols(x) for x in (origins, directions, a, b, c))
    e1, e2 = _sub(b, a), _sub(c, a)
    p = _cross(d, e2)
    det = _dot(e1, p)
    s = _sub(o, a)
    q = _cross(s, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        u = _dot(s, p) * inv
        v = _dot(d, q) * inv
        t = _dot(e2, q) * inv
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, np.inf)


def _segment_distance(p: Cols, a: Cols, b: Cols) -> np.ndarray:
    """(M,) distance from points p to segments (a, b)."""
    ab, ap = _sub(b, a), _sub(p, a)
    den = _dot(ab, ab)
    s = np.clip(_dot(ap, ab) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    r = (ap[0] - s * ab[0], ap[1] - s * ab[1], ap[2] - s * ab[2])
    return np.sqrt(_dot(r, r))


def point_triangle_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(M,) distance from points (M, 3) to the closest point of triangle (a, b, c) (each
    (M, 3)), row by row: to the plane where the point projects inside the triangle, else
    to the nearest of its three edges (also for degenerate triangles)."""
    p, a, b, c = (_cols(x) for x in (points, a, b, c))
    n = _cross(_sub(b, a), _sub(c, a))
    nn = _dot(n, n)
    inside = nn > 0
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= _dot(_cross(_sub(y, x), _sub(p, x)), n) >= 0
    plane = np.abs(_dot(_sub(p, a), n)) / np.sqrt(np.where(inside, nn, 1.0))
    edges = np.minimum(np.minimum(_segment_distance(p, a, b), _segment_distance(p, b, c)),
                       _segment_distance(p, c, a))
    return np.where(inside, plane, edges)


class NearestPoints:
    """Exact nearest neighbours among fixed 3D points (M, 3): OpenCV's single k-d tree (FLANN's
    ``KDTreeSingleIndex``, exact at eps 0). The same partners as scipy's ``cKDTree`` (but for
    ties closer than float32 resolves) without scipy.spatial's import (~0.45 s alone, 0.11-0.16
    s after scipy.sparse): select-frames' ICP, complete-head's mouth sets, ``Surface.within``.
    The tree holds float32 coordinates (sub-micron at arm's length), the distances returned
    are recomputed in float64."""

    def __init__(self, points: np.ndarray):
        import cv2

        self.points = np.asarray(points, np.float64)
        if not len(self.points):
            raise ValueError("NearestPoints needs at least one point")
        # float32 about the points' centre: the coordinates' rounding (nm at a face's size) only
        # matters to near-exact ties
        self._origin = self.points.mean(axis=0)
        # algorithm 4: FLANN_INDEX_KDTREE_SINGLE
        self._index = cv2.flann_Index(np.ascontiguousarray(self.points - self._origin, np.float32),
                                      {"algorithm": 4, "leaf_max_size": 10})

    def query(self, queries: np.ndarray, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Distance (Q,) to and index (Q,) int64 of each query point's (Q, 3) nearest point; as
        ``cKDTree.query``: distance inf and index M (one past the last) where the nearest is
        not closer than ``distance_upper_bound``."""
        q = np.asarray(queries, np.float64)
        if not len(q):
            return np.zeros(0), np.zeros(0, np.int64)
        j = self._index.knnSearch(np.ascontiguousarray(q - self._origin, np.float32), 1,
                                  params={"eps": 0.0})[0][:, 0].astype(np.int64)
        d = np.linalg.norm(q - self.points[j], axis=1)
        far = ~(d < distance_upper_bound)
        return np.where(far, np.inf, d), np.where(far, len(self.points), j)


def overlapping_balls(centres_a: np.ndarray, radii_a: np.ndarray, centres_b: np.ndarray,
                      radii_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) (each (K,) int64) of the balls that overlap or touch:
    |centres_a[i] - centres_b[j]| <= radii_a[i] + radii_b[j]. centres (A, D) and (B, D).

    k-d trees' pairs within the largest reach, per class of radius (the balls within twice
    the median radius, and the rest), after dropping the balls that reach no other's box."""
    from scipy.spatial import cKDTree

    ca, cb = np.asarray(centres_a, np.float64), np.asarray(centres_b, np.float64)
    ra, rb = np.asarray(radii_a, np.float64), np.asarray(radii_b, np.float64)
    ia = _reaching(ca, ra, cb, rb)
    ib = _reaching(cb, rb, ca[ia], ra[ia])
    out_i, out_j = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    classes_b = [(g, cKDTree(cb[g])) for g in _radius_classes(rb[ib]) for g in [ib[g]]]
    for ga in _radius_classes(ra[ia]):
        ga = ia[ga]
        tree = cKDTree(ca[ga])
        for gb, tree_b in classes_b:
            reach = ra[ga].max() + rb[gb].max()
            m = tree.sparse_distance_matrix(tree_b, reach * (1 + 1e-9) + 1e-300, output_type="ndarray")
            i, j = ga[m["i"]], gb[m["j"]]
            keep = m["v"] <= ra[i] + rb[j]
            out_i.append(i[keep])
            out_j.append(j[keep])
    return np.concatenate(out_i), np.concatenate(out_j)


def _reaching(ca: np.ndarray, ra: np.ndarray, cb: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Indices of the balls (ca, ra) that reach the box around all balls (cb, rb)."""
    if not len(rb):
        return np.zeros(0, np.int64)
    lo, hi = (cb - rb[:, None]).min(0), (cb + rb[:, None]).max(0)
    gap = np.maximum(np.maximum(lo - ca, ca - hi), 0.0)
    return np.flatnonzero(np.einsum("ij,ij->i", gap, gap) <= ra ** 2)


def _radius_classes(r: np.ndarray) -> list[np.ndarray]:
    """Indices into r of the radii up to twice the median and of the larger ones (the
    non-empty classes)."""
    if not len(r):
        return []
    big = r > 2 * np.median(r)
    return [g for g in (np.flatnonzero(~big), np.flatnonzero(big)) if len(g)]


def triangle_balls(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Balls that hold the triangles: centroids (F, 3) and radii (F,) (the farthest corner,
    a hair more, so that rounding never drops a pair that touches at a corner)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    centre = (a + b + c) / 3
    r2 = np.maximum(np.maximum(_dot(*[_cols(a - centre)] * 2), _dot(*[_cols(b - centre)] * 2)),
                    _dot(*[_cols(c - centre)] * 2))
    return centre, np.sqrt(r2) * (1 + 1e-9)
