"""Depth maps as surfaces: back-projection, pixel-grid triangulation, fusion of several views.

Used by the fitting baselines (mean-face alignment, non-rigid ICP) and by optimize's depth
refinement. Frames: each depth map is in its view's (upright) camera; ``fused_depth`` moves
the views into one frame with given view -> frame transforms.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics
from ..errors import InputError
from ..register import rigid
from ..register.surface import Surface, submesh


def read_depth(root: Path, view: dict) -> tuple[np.ndarray, Intrinsics]:
    """(H, W) float64 depth (0 = none) and its intrinsics, of one views.json entry under ``root``."""
    path = Path(root) / view["depth"]
    d = artefacts.read_exr(path)
    d = np.asarray(d[..., 0] if d.ndim == 3 else d, np.float64)
    K = Intrinsics.from_json(view.get("depth_intrinsics") or view["color_intrinsics"])
    if d.shape != (K.height, K.width):
        K = K.scaled(d.shape[1], d.shape[0])
    return np.where(np.isfinite(d) & (d > 0), d, 0.0), K


def depth_points(depth: np.ndarray, K: Intrinsics, stride: int = 1) -> np.ndarray:
    """Back-projected valid pixels (M, 3), camera frame, every ``stride``-th pixel each way."""
    v, u = np.nonzero(depth[::stride, ::stride] > 0)
    v, u = v * stride, u * stride
    z = depth[v, u]
    return np.column_stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])


def depth_mesh(depth: np.ndarray, K: Intrinsics, max_jump: float = 0.006,
               max_angle_deg: float = 78.0) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a depth map on its pixel grid: vertices (M, 3) camera frame, triangles (F, 3).

    Two triangles per 2x2 block of valid pixels, dropped when their depths spread more than
    ``max_jump`` metres or when they are seen at more than ``max_angle_deg`` from their normal:
    the "curtains" a grid triangulation hangs across silhouettes and occlusions (behind the
    nose in a side view) are steep to the ray, while skin the sensor measured is not.
    """
    valid = depth > 0
    idx = np.full(depth.shape, -1, np.int64)
    idx[valid] = np.arange(int(valid.sum()))
    pts = depth_points(depth, K)                                 # same row-major order as idx
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    za, zb, zc, zd = depth[:-1, :-1], depth[:-1, 1:], depth[1:, :-1], depth[1:, 1:]
    tris = []
    for (i, j, k), (zi, zj, zk) in (((a, c, b), (za, zc, zb)), ((b, c, d), (zb, zc, zd))):
        good = (i >= 0) & (j >= 0) & (k >= 0)
        good &= np.maximum(np.maximum(zi, zj), zk) - np.minimum(np.minimum(zi, zj), zk) <= max_jump
        tris.append(np.stack([i[good], j[good], k[good]], axis=1))
    tris = np.concatenate(tris)
    p0, p1, p2 = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    n = np.cross(p1 - p0, p2 - p0)
    ray = (p0 + p1 + p2) / 3.0
    cos = np.abs((n * ray).sum(axis=1)) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1), 1e-30)
    return pts, tris[cos >= np.cos(np.radians(max_angle_deg))]


def crop_near(points: np.ndarray, triangles: np.ndarray | None, surface: Surface,
              max_distance: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Keep the points (M, 3) within max_distance of a surface (and the triangles among them)."""
    lo = surface.vertices.min(axis=0) - max_distance
    hi = surface.vertices.max(axis=0) + max_distance
    keep = np.all((points >= lo) & (points <= hi), axis=1)     # cheap box test first
    if keep.any():
        keep[keep] = surface.within(points[keep], max_distance)
    if triangles is None:
        return points[keep], None
    idx, tris = submesh(triangles, keep, len(points))
    return points[idx], tris


def _crop_to(depth: np.ndarray, K: Intrinsics, points: np.ndarray, margin_m: float) -> tuple[np.ndarray, Intrinsics]:
    """The part of a depth map (and its intrinsics) that can hold points within ``margin_m`` of
    ``points`` (M, 3, this camera): their projected box, grown by the margin at their nearest
    depth. Triangulating only that saves most of the work on a face that fills a fifth of
    the image."""
    z = points[:, 2]
    if not (z > 1e-3).all():
        return depth, K                          # points behind the camera: keep everything
    u, v = points[:, 0] / z * K.fx + K.cx, points[:, 1] / z * K.fy + K.cy
    pad = margin_m / max(float(z.min()) - margin_m, 1e-3) * max(K.fx, K.fy) + 2
    x0, x1 = int(np.clip(np.floor(u.min() - pad), 0, K.width)), int(np.clip(np.ceil(u.max() + pad) + 1, 0, K.width))
    y0, y1 = int(np.clip(np.floor(v.min() - pad), 0, K.height)), int(np.clip(np.ceil(v.max() + pad) + 1, 0, K.height))
    if x1 - x0 < 2 or y1 - y0 < 2:
        return depth[:0, :0], K
    return depth[y0:y1, x0:x1], dataclasses.replace(K, width=x1 - x0, height=y1 - y0, cx=K.cx - x0, cy=K.cy - y0)


def fused_depth(root: Path, views: list[dict], view_to_frame: list[np.ndarray], near: Surface,
                crop_m: float = 0.02, max_jump: float = 0.006, drop: list[np.ndarray | None] | None = None,
                offsets: list[np.ndarray | None] | None = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Every view's depth, triangulated, moved into one frame by its (4, 4) ``view_to_frame``
    and cropped to within ``crop_m`` of ``near`` (that frame): vertices (M, 3), triangles (F, 3),
    per-view counts. ``drop``: per view, None or an (H, W) bool mask of depth pixels to leave
    out (facial hair); ``offsets``: per view, None or (H, W) metres added to its valid depth
    (``terrace_blur.offsets``)."""
    vs, ts, counts, offset = [], [], [], 0
    for i, (v, to_frame) in enumerate(zip(views, view_to_frame)):
        to_frame = np.asarray(to_frame, np.float64)
        depth, K = read_depth(root, v)
        if offsets is not None and offsets[i] is not None and offsets[i].shape == depth.shape:
            depth = np.where(depth > 0, depth + offsets[i], 0.0)
        if drop is not None and drop[i] is not None and drop[i].shape == depth.shape:
            depth = np.where(drop[i], 0, depth)
        depth, K = _crop_to(depth, K, rigid.apply(np.linalg.inv(to_frame), near.vertices), crop_m)
        p, t = depth_mesh(depth, K, max_jump)
        p = rigid.apply(to_frame, p)
        p, t = crop_near(p, t, near, crop_m)
        counts.append({"group": v["group"], "vertices": int(len(p)), "triangles": int(len(t))})
        vs.append(p), ts.append(t + offset)
        offset += len(p)
    V, T = np.concatenate(vs), np.concatenate(ts)
    if len(T) < 100:
        raise InputError(Path(root) / "views.json", "the views' depth has almost no surface near the face")
    return V, T, counts


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per ``voxel``-sized cube (the first in input order), sorted.

    Overlapping views sample the same skin several times and a pixel grid samples surfaces
    seen obliquely (nose sides) sparsely: thinning to one sample per cube weighs the surface
    by area, not by how many pixels happened to see it."""
    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    return np.sort(first)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M,) int64 key of the ``voxel``-sized cube of each point (M, 3): equal keys, equal cubes,
    ordered as the cubes' (i, j, k) rows. One integer per point: ``np.unique`` sorts these ~10x
    faster than the (M, 3) rows (``axis=0`` sorts them as opaque byte strings)."""
    ijk = np.floor(np.asarray(points) / voxel).astype(np.int64)
    if not len(ijk):
        return np.zeros(0, np.int64)
    ijk -= ijk.min(axis=0)
    n = ijk.max(axis=0) + 1
    if float(n[0]) * float(n[1]) * float(n[2]) >= 2.0 ** 62:     # points metres apart at a fine voxel
        _, key = np.unique(ijk, axis=0, return_inverse=True)
        return key.ravel().astype(np.int64)
    return (ijk[:, 0] * n[1] + ijk[:, 1]) * n[2] + ijk[:, 2]

