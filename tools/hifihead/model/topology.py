"""What later stages need from a mesh topology: mirror map, edge rings, region weights."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:   # scipy.sparse (~0.2 s) is imported where the adjacency is built: head-textures needs none
    from scipy import sparse


def mirror_map(vertices: np.ndarray, groups: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Left/right partner of every vertex of a mesh that is symmetric about the plane x = 0.

    vertices: (N, 3). groups: pairs (source, target) of vertex index arrays: the mirror image
    (-x, y, z) of each source vertex is matched to its nearest target vertex. A part that is
    its own mirror image (the face) is (idx, idx); a left/right pair of parts (the eyeballs)
    gives two entries (left, right) and (right, left). Matching within parts keeps a vertex
    from pairing with a nearby vertex of another part (teeth, gums, lashes interleave).

    Returns (partner (N,) int64, distance (N,) float64: how far the mirrored vertex lies from
    its partner; vertices in no group map to themselves with distance 0).
    """
    from scipy.spatial import cKDTree      # here: ~0.1 s of import the topology's other users skip

    partner = np.arange(len(vertices))
    dist = np.zeros(len(vertices))
    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    for src, dst in groups:
        d, j = cKDTree(vertices[dst]).query(mirrored[src])
        partner[src] = dst[j]
        dist[src] = d
    return partner, dist


def vertex_adjacency(triangles: np.ndarray, n_vertices: int) -> sparse.csr_matrix:
    """Symmetric (N, N) 0/1 adjacency matrix of the mesh's edges."""
    from scipy import sparse

    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices)).tocsr()
    a.data[:] = 1.0
    return a


def ring_distance(adjacency: sparse.csr_matrix, seeds: np.ndarray, max_rings: int) -> np.ndarray:
    """Edge-ring distance (N,) from a boolean seed set, capped at ``max_rings`` + 1."""
    n = adjacency.shape[0]
    dist = np.full(n, max_rings + 1, np.int64)
    front = seeds.astype(bool).copy()
    dist[front] = 0
    reached = front.copy()
    for r in range(1, max_rings + 1):
        front = (adjacency @ front.astype(np.float64) > 0) & ~reached
        if not front.any():
            break
        dist[front] = r
        reached |= front
    return dist


def polygon_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Signed distance (M,) of 2D points (M, 2) to a convex polygon (P, 2): negative inside."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    ab = b - a                                            # (P, 2)
    ap = points[:, None, :] - a[None]                     # (M, P, 2)
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)
    # inside a counter-clockwise convex polygon: left of every edge
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)
    return np.where(inside, -d, d)


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Vertices (P, 2) of the convex hull of 2D points, counter-clockwise."""
    from scipy.spatial import ConvexHull
    return points[ConvexHull(points).vertices]


def smooth_falloff(signed_distance: np.ndarray, core: float, band: float) -> np.ndarray:
    """Weight 1 up to ``core`` outside the boundary, smoothstep to 0 over a further ``band``."""
    t = np.clip((signed_distance - core) / band, 0.0, 1.0)
    return (1.0 - t * t * (3.0 - 2.0 * t)).astype(np.float32)
