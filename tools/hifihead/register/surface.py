"""Point-to-triangle queries on a triangle mesh, and the small mesh utilities around them.

Closest points come from Open3D's RaycastingScene (a BVH; exact point-to-triangle, not
point-to-vertex). The scene stores float32, so coordinates are shifted by the mesh's centroid
first: at a camera distance of 0.5 m float32 would otherwise cost ~0.05 um, which is harmless,
but a scene built on a head 10 m from the origin would not be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import NearestPoints, triangle_normals
from ..o3d import o3d   # open3d without open3d.ml (hifihead/o3d.py)


@dataclass
class Closest:
    """Closest points on a surface for M query points."""

    points: np.ndarray      # (M, 3) float64, the closest surface points
    distance: np.ndarray    # (M,) float64, Euclidean distance query -> surface
    triangle: np.ndarray    # (M,) int64, index of the triangle the closest point lies on
    bary: np.ndarray        # (M, 3) float64 barycentric weights of that triangle's corners
    normal: np.ndarray      # (M, 3) float64 unit normal of that triangle (winding order)
    on_boundary: np.ndarray  # (M,) bool: the closest point lies on an open (boundary) edge


class Surface:
    """A triangle mesh prepared for closest-point queries.

    vertices: (N, 3) float, triangles: (F, 3) int. Degenerate (zero-area) triangles are kept
    in the index space; Open3D returns some of them as closest (a point, a segment) and
    ignores others.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, boundary_edge: np.ndarray | None = None):
        self.vertices = np.asarray(vertices, np.float64)
        self.triangles = np.asarray(triangles, np.int64)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3 or len(self.triangles) == 0:
            raise ValueError("a surface needs at least one triangle")
        self.offset = self.vertices.mean(axis=0)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((self.vertices - self.offset).astype(np.float32)),
                                  o3d.core.Tensor(self.triangles.astype(np.uint32)))
        # (F, 3): edge k opposite corner k; pass it in when the topology repeats (a moving mesh)
        self.boundary_edge = boundary_edge_mask(self.triangles) if boundary_edge is None else boundary_edge
        self._corner_search = None               # ``within``'s nearest-corner index, built on first use

    def closest(self, points: np.ndarray) -> Closest:
        """Closest surface point of each query point (M, 3)."""
        points = np.asarray(points, np.float64)
        r = self._scene.compute_closest_points(o3d.core.Tensor((points - self.offset).astype(np.float32)))
        tri = r["primitive_ids"].numpy().astype(np.int64)
        uv = r["primitive_uvs"].numpy().astype(np.float64)
        bary = np.column_stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]])
        # recompute the point in float64 from the barycentrics: exact up to the BVH's choice
        closest = np.einsum("mk,mkd->md", bary, self.vertices[self.triangles[tri]])
        normal = r["primitive_normals"].numpy().astype(np.float64)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        # on an edge when the opposite corner's weight vanishes; open edges are the boundary
        eps = 1e-4
        on_edge = bary < eps
        on_boundary = (on_edge & self.boundary_edge[tri]).any(axis=1)
        return Closest(closest, np.linalg.norm(points - closest, axis=1), tri, bary, normal, on_boundary)

    def within(self, points: np.ndarray, distance: float) -> np.ndarray:
        """(M,) bool: the point (M, 3) lies within ``distance`` of the surface, as
        ``closest(points).distance <= distance`` says (to the query's float32 rounding, nm),
        mostly without its query. Every point of a triangle is within its circumradius (at most
        the longest edge / sqrt 3) of a corner, and a corner of a proper triangle lies on the
        surface, so the distance to the nearest corner decides all points but those whose
        nearest corner is just beyond the distance (~3-7 % of a depth map cropped to a face at
        2 cm; the query took 2/3 of the time)."""
        points = np.asarray(points, np.float64)
        if not len(points):
            return np.zeros(0, bool)
        if self._corner_search is None:          # once per surface: a stage crops several views by one
            corners, proper, reach = self._corners()
            self._corner_search = NearestPoints(corners), proper, reach
        corners, proper, reach = self._corner_search
        d, nearest = corners.query(points)
        inside = (d <= distance) & proper[nearest]
        unsure = ~inside & (d <= distance + reach)
        if unsure.any():
            inside[unsure] = self.closest(points[unsure]).distance <= distance
        return inside

    def _corners(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The triangles' corners (C, 3); whether each is a corner of a proper triangle (C,)
        bool (Open3D returns some degenerate triangles and ignores others: slivers count as
        degenerate); and a bound on any surface point's distance to its triangle's nearest
        corner, with 1e-9 relative slack for the float64 arithmetic."""
        e = self.vertices[self.triangles[:, [1, 2, 0]]] - self.vertices[self.triangles]     # (F, 3, 3)
        sq = np.einsum("fkd,fkd->fk", e, e).max(axis=1)                                   # longest edge^2
        area2 = np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)                       # 2 x area
        ids, inverse = np.unique(self.triangles, return_inverse=True)
        proper = np.zeros(len(ids), bool)
        proper[inverse.reshape(-1, 3)[area2 > 1e-6 * sq]] = True
        return self.vertices[ids], proper, float(np.sqrt(sq.max()) / np.sqrt(3.0)) * (1 + 1e-9)


def boundary_edge_mask(triangles: np.ndarray) -> np.ndarray:
    """(F, 3) bool: edge k of each triangle (the one opposite corner k) belongs to one triangle only."""
    t = np.asarray(triangles, np.int64)
    edges = np.stack([t[:, [1, 2]], t[:, [2, 0]], t[:, [0, 1]]], axis=1).reshape(-1, 2)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    key = lo * (int(t.max()) + 1) + hi            # 1-D keys: much faster than unique rows
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return (counts[inverse.ravel()] == 1).reshape(-1, 3)


def boundary_vertex_mask(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(N,) bool: the vertex lies on an open edge of the mesh."""
    t = np.asarray(triangles, np.int64)
    be = boundary_edge_mask(t)
    ends = np.stack([t[:, [1, 2]], t[:, [2, 0]], t[:, [0, 1]]], axis=1)[be]
    mask = np.zeros(n_vertices, bool)
    mask[ends.ravel()] = True
    return mask


def submesh(triangles: np.ndarray, keep_vertices: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles whose three corners are all kept, re-indexed to the kept vertices.

    keep_vertices: vertex indices (K,) or a bool mask (N,). Returns (kept vertex indices (K',)
    in increasing order, re-indexed triangles (F', 3)). Vertices left without a triangle are
    still kept: they are points of the region even when their triangles straddle its border.
    """
    mask = np.zeros(n_vertices, bool)
    keep = np.asarray(keep_vertices)
    mask[keep if keep.dtype != bool else np.flatnonzero(keep)] = True
    t = np.asarray(triangles, np.int64)
    tri_keep = mask[t].all(axis=1)
    idx = np.flatnonzero(mask)
    remap = np.full(n_vertices, -1, np.int64)
    remap[idx] = np.arange(len(idx))
    return idx, remap[t[tri_keep]]


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, per_m2: float,
                   seed: int = 0, max_points: int = 500_000) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a mesh: (points (M, 3), triangle index (M,)).

    Deterministic for a seed. The expected count is area * per_m2 (capped at max_points), so
    the samples do not depend on how finely the mesh happens to be triangulated.
    """
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    _, area = triangle_normals(v, t)
    total = area.sum()
    if total <= 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    density = min(per_m2, max_points / total)
    rng = np.random.default_rng(seed)
    # stochastic rounding keeps small triangles represented in expectation
    counts = np.floor(area * density + rng.random(len(area))).astype(np.int64)
    tri = np.repeat(np.arange(len(t)), counts)
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    s = np.sqrt(r1)
    w = np.column_stack([1 - s, s * (1 - r2), s * r2])
    return np.einsum("mk,mkd->md", w, v[t[tri]]), tri
