"""Initial texture: unwrap each view into UV tile 0, blend, fit the albedo model.

1. ``texel_layout``: which face triangle / barycentric each texel of the UV map covers.
2. ``unwrap_view``: per texel, the camera-frame surface point of the fitted shape, projected
   into the view; visible where the z-buffer depth (``render.zbuffer``) agrees; colour sampled bilinearly
   (linear RGB) and a quality weight = cos(normal, view ray).
3. ``view_masks``: each texel goes to the view that sees it best, the views' landmark hulls
   (the detected face region) preferred and the front view favoured inside its hull (the
   paper's predefined front/left/right masks, derived here from the landmarks).
4. ``pyramid_blend``: Laplacian pyramid blending of the partial maps with those masks.
5. ``fit_albedo``: ridge regression of the albedo coefficients to the blended map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..arrays import float32
from ..capture.camera import Intrinsics
from ..render.uv import bake_vertex_attribute, nearest_inside_approx, uv_rasterize_numpy
from ..render.zbuffer import perspective_depth


@dataclass
class TexelLayout:
    triangle: np.ndarray      # (R, R) int64 into the model's triangles, -1 off the charts
    bary: np.ndarray          # (R, R, 3) float32

    @property
    def mask(self) -> np.ndarray:
        return self.triangle >= 0


def texel_layout(uv: np.ndarray, triangle_uv: np.ndarray, face_triangles: np.ndarray,
                 resolution: int) -> TexelLayout:
    """Rasterise the face triangles (F',) of UV tile 0 at ``resolution``."""
    tid, bary = uv_rasterize_numpy(uv, triangle_uv[face_triangles], resolution, tile=0)
    tri = np.where(tid >= 0, np.asarray(face_triangles)[np.maximum(tid, 0)], -1)
    return TexelLayout(tri.astype(np.int64), bary)


def bake(layout: TexelLayout, values: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per-vertex values (N, C) -> (R, R, C) at the texels (0 off the charts)."""
    return bake_vertex_attribute(values, triangles, layout.triangle, layout.bary)


def bake_texels(layout: TexelLayout, vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                T: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Texel surface points and normals (R, R, 3) float64 of a shape (N, 3) with normals
    (N, 3); with a rigid transform T (4, 4), in its frame (points moved, normals rotated)."""
    PN = bake(layout, np.concatenate([vertices, normals], axis=1), triangles).astype(np.float64)
    P, N = PN[..., :3], PN[..., 3:]
    if T is not None:
        P, N = P @ T[:3, :3].T + T[:3, 3], N @ T[:3, :3].T
    return P, N


@dataclass
class Visibility:
    """What a view's camera sees of a shape, independent of the UV resolution: the z-buffer
    depth (H, W) float32 of the nearest surface and the solid mask (H, W) uint8, the
    rendered silhouette eroded by ``edge_px``."""
    depth: np.ndarray
    solid: np.ndarray


def view_visibility(vertices_cam: np.ndarray, triangles: np.ndarray, K: Intrinsics, edge_px: int = 2) -> Visibility:
    """Z-buffer of the shape (N, 3) in the camera frame, all triangles (F, 3) (eyes and mouth
    occlude too). Pixels within ``edge_px`` of the silhouette are not solid: a small shape or
    pose error there samples background."""
    V = np.asarray(vertices_cam, np.float64)
    vz = np.where(V[:, 2] > 1e-9, V[:, 2], 1.0)
    z = perspective_depth(np.stack([K.fx * V[:, 0] / vz + K.cx, K.fy * V[:, 1] / vz + K.cy], axis=1), triangles,
                          K.width, K.height, V[:, 2])
    covered = np.isfinite(z)
    solid = covered.astype(np.uint8)
    if edge_px > 0:
        solid = cv2.erode(solid, np.ones((2 * edge_px + 1,) * 2, np.uint8))
    return Visibility(np.where(covered, z, 0.0).astype(np.float32), solid)


def unwrap_view(vertices_cam: np.ndarray, normals_cam: np.ndarray | None, triangles: np.ndarray,
                layout: TexelLayout, image: np.ndarray, K: Intrinsics, depth_tol: float = 0.004,
                edge_px: int = 2, texels: tuple[np.ndarray, np.ndarray] | None = None,
                visibility: Visibility | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Partial texture of one view.

    vertices_cam, normals_cam: (N, 3) fitted shape in the view's camera frame; triangles (F, 3)
    (all of them: eyes and mouth occlude too); image: (H, W, 3) float32 linear RGB.
    Returns colour (R, R, 3) float32, weight (R, R) float32 in [0, 1] (0 = unseen) and the
    texels' pixel coordinates (R, R, 2) (NaN where unseen). Pixels within ``edge_px`` of the
    rendered silhouette are not used: a small shape or pose error there samples background.
    texels: optional (points, normals) (R, R, 3) of the texels in this camera frame, e.g.
    ``bake_texels`` once in model coordinates, moved rigidly per view (barycentric
    interpolation commutes with rigid motions); then ``normals_cam`` is not used.
    visibility: the view's ``view_visibility`` of the same shape, when several layouts are
    unwrapped from one view (it does not depend on the layout); then ``edge_px`` is its.
    """
    if texels is None:
        P = bake(layout, vertices_cam, triangles).astype(np.float64)
        N = bake(layout, normals_cam, triangles).astype(np.float64)
    else:
        P, N = (np.asarray(x, np.float64) for x in texels)
    if visibility is None:
        visibility = view_visibility(vertices_cam, triangles, K, edge_px)
    inside = layout.mask & (P[..., 2] > 1e-3)
    z = np.where(inside, P[..., 2], 1.0)
    px = K.fx * P[..., 0] / z + K.cx
    py = K.fy * P[..., 1] / z + K.cy
    ix, iy = np.rint(px).astype(np.int64), np.rint(py).astype(np.int64)
    inside &= (ix >= 0) & (ix < K.width) & (iy >= 0) & (iy < K.height)
    ix, iy = np.clip(ix, 0, K.width - 1), np.clip(iy, 0, K.height - 1)
    d = visibility.depth[iy, ix]
    hit = visibility.solid[iy, ix] > 0
    visible = inside & hit & (np.abs(d - P[..., 2]) < depth_tol)
    ray = P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-12)
    n = N / np.maximum(np.linalg.norm(N, axis=-1, keepdims=True), 1e-12)
    cos = np.clip(-(n * ray).sum(-1), 0.0, 1.0)
    weight = np.where(visible, cos, 0.0).astype(np.float32)
    colour = cv2.remap(np.ascontiguousarray(image, np.float32), px.astype(np.float32), py.astype(np.float32),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    colour[weight <= 0] = 0
    pix = np.where(visible[..., None], np.stack([px, py], -1), np.nan)
    return colour, weight, pix


def hull_mask(points2d: np.ndarray, K: Intrinsics, dilate_px: int = 0) -> np.ndarray:
    """(H, W) bool: inside the convex hull of the valid 2D landmarks (L, 2) (NaN = missing)."""
    pts = points2d[np.isfinite(points2d).all(axis=1)]
    m = np.zeros((K.height, K.width), np.uint8)
    if len(pts) >= 3:
        cv2.fillConvexPoly(m, cv2.convexHull(np.round(pts).astype(np.int32)), 1)
        if dilate_px:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2))
    return m.astype(bool)


def sample_mask(mask: np.ndarray, pix: np.ndarray) -> np.ndarray:
    """(R, R) bool: the image mask (H, W) at the texels' pixels (R, R, 2), False where NaN."""
    ok = np.isfinite(pix).all(-1)
    x = np.clip(np.rint(np.nan_to_num(pix[..., 0])).astype(np.int64), 0, mask.shape[1] - 1)
    y = np.clip(np.rint(np.nan_to_num(pix[..., 1])).astype(np.int64), 0, mask.shape[0] - 1)
    return ok & mask[y, x]


def view_masks(weights: list[np.ndarray], in_hull: list[np.ndarray], front: int | None = 0,
               front_bias: float = 1.5, outside_hull: float = 0.3, min_weight: float = 0.1,
               smooth: float = 3.0) -> np.ndarray:
    """Hard per-view masks (V, R, R) float32: each texel to the view with the best score
    w * (1 inside its landmark hull, ``outside_hull`` outside) (x ``front_bias`` for the front
    inside its hull); texels no view sees with weight >= ``min_weight`` stay unassigned.
    Scores are Gaussian-smoothed (``smooth`` texels) first, so masks come out as a few
    compact regions rather than speckle."""
    score = np.stack([w * np.where(h, 1.0, outside_hull) for w, h in zip(weights, in_hull)])
    if front is not None:
        score[front] *= np.where(in_hull[front], front_bias, 1.0)
    if smooth > 0:
        score = np.stack([cv2.GaussianBlur(s.astype(np.float32), (0, 0), smooth) for s in score])
    best = score.argmax(axis=0)
    seen = np.stack(weights).max(axis=0) >= min_weight
    return np.stack([(best == v) & seen & (weights[v] >= min_weight) for v in range(len(weights))]).astype(np.float32)


def pyramid_blend(images: list[np.ndarray], masks: np.ndarray, levels: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Laplacian pyramid blending (Burt & Adelson) of (R, R, 3) maps with masks (V, R, R).

    Each map is first extended beyond its mask with its nearest masked texel, so the coarse
    levels see no black border. Returns the blend (R, R, 3) and the covered mask (R, R) bool.
    """
    covered = masks.sum(0) > 0
    acc_num = None
    lap_sum: list[np.ndarray] = []
    weight_sum: list[np.ndarray] = []
    for img, m in zip(images, masks):
        if not m.any():
            continue
        rows, cols = nearest_inside_approx(m > 0)      # padding only: the chamfer nearest will do
        img = np.ascontiguousarray(img[rows, cols], np.float32)
        gi, gm = [img], [np.ascontiguousarray(m, np.float32)]
        for _ in range(levels - 1):
            gi.append(cv2.pyrDown(gi[-1]))
            gm.append(cv2.pyrDown(gm[-1]))
        lap = [gi[k] - cv2.pyrUp(gi[k + 1], dstsize=gi[k].shape[1::-1]) for k in range(levels - 1)] + [gi[-1]]
        if acc_num is None:
            lap_sum = [np.zeros_like(x) for x in lap]
            weight_sum = [np.zeros_like(x) for x in gm]
            acc_num = True
        for k in range(levels):
            lap_sum[k] += lap[k] * gm[k][..., None]
            weight_sum[k] += gm[k]
    if acc_num is None:
        r = masks.shape[1]
        return np.zeros((r, r, 3), np.float32), covered
    out = lap_sum[-1] / np.maximum(weight_sum[-1], 1e-6)[..., None]
    for k in range(levels - 2, -1, -1):
        out = cv2.pyrUp(out, dstsize=lap_sum[k].shape[1::-1]) + lap_sum[k] / np.maximum(weight_sum[k], 1e-6)[..., None]
    return out.astype(np.float32), covered


def fit_albedo(target: np.ndarray, valid: np.ndarray, mean: np.ndarray, basis: np.ndarray,
               reg: float = 1.0, sigma: float = 0.05, stride: int = 1) -> np.ndarray:
    """Ridge regression of albedo coefficients (K,) to a map.

    target: (R, R, 3); valid: (R, R) bool; mean (R, R, 3), basis (K, R, R, 3) one std per mode
    (memory-mapped is fine); sigma: per-texel colour noise, so reg = 1 is the MAP estimate;
    stride: use every stride-th texel in both directions (the basis is smooth; 512 -> 256
    cuts the cost four times).
    """
    s = slice(None, None, stride)
    v = valid[s, s]
    K = basis.shape[0]
    B = float32(basis[:, s, s][:, v]).reshape(K, -1)                     # (K, M*3), gathered as stored
    r = (np.asarray(target, np.float32)[s, s][v] - np.asarray(mean, np.float32)[s, s][v]).reshape(-1)
    # sigma relative to the texel density used: a map's worth of evidence does not change with stride
    scale = float(stride * stride) / sigma**2
    lhs = (B @ B.T).astype(np.float64) * scale + reg * np.eye(K)
    rhs = (B @ r).astype(np.float64) * scale
    return np.linalg.solve(lhs, rhs)
