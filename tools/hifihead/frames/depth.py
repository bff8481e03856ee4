"""Depth preprocessing for the kept frames, and lifting landmarks to 3D.

``register_to_color`` puts a stored depth map into the upright colour camera's viewpoint, on a
grid of the depth map's own resolution whose intrinsics are the colour intrinsics scaled to
it (``same_viewpoint`` captures: a rotation and, at most, a rescale; ``depth_to_color``
captures: every depth pixel is moved into the colour camera and splatted with a z-buffer).

``preprocess`` then, in order:

1. discards depth outside ``range_m`` (default 0.2-1 m: the paper says 40 cm - 1 m, its code
   keeps 10 cm - 1 m; real TrueDepth portraits put the face at 0.30-0.39 m);
2. removes flying pixels: a pixel more than ``edge_jump_m`` behind the nearest valid depth of
   its 3x3 neighbourhood is the far side of a depth edge (in-between values that sensors
   produce at silhouettes), twice over;
3. fills holes only where they are enclosed: a hole pixel gets the mean of the valid depths
   in its (2r+1)^2 window when valid depth lies within ``fill_radius_px`` on all four sides
   (left, right, up, down) and those depths agree within ``fill_max_spread_m``. A pixel
   outside the face silhouette has no valid depth on its outer side, so no depth is ever
   invented across the silhouette, and a hole between the face and something behind it fails
   the agreement test;
4. applies a small bilateral filter (``bilateral_diameter`` px, range sigma
   ``bilateral_sigma_m``); invalid pixels (0) get no weight from and give none to valid ones,
   since their difference is far beyond the range kernel. Pixels invalid before the filter
   stay invalid.

All steps are whole-image OpenCV / numpy operations.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..capture.camera import Intrinsics, rotate_image, rotation_matrix
from .settings import Depth


def register_to_color(depth: np.ndarray, depth_K: Intrinsics, color_K: Intrinsics, rotation: int,
                      depth_to_color: np.ndarray | None = None) -> tuple[np.ndarray, Intrinsics]:
    """Stored depth (H, W) -> upright depth in the colour camera's frame and its intrinsics.

    depth_K, color_K: the stored frames' intrinsics; rotation: rotation_to_upright (degrees
    clockwise); depth_to_color: optional 4x4 rigid transform between the stored cameras."""
    up = rotate_image(depth, rotation)
    dK = depth_K.rotated(rotation)
    target = color_K.rotated(rotation).scaled(dK.width, dK.height)
    if registered_by_rotation(depth_K, color_K, rotation, depth_to_color):
        return up.astype(np.float32), target
    # general case: back-project, move, project, z-buffer
    T = np.eye(4) if depth_to_color is None else np.asarray(depth_to_color, np.float64).reshape(4, 4)
    P = rotation_matrix(rotation)
    T_up = np.eye(4)
    T_up[:3, :3] = P @ T[:3, :3] @ P.T
    T_up[:3, 3] = P @ T[:3, 3]
    v, u = np.nonzero(up > 0)
    z = up[v, u].astype(np.float64)
    pts = np.stack([(u - dK.cx) / dK.fx * z, (v - dK.cy) / dK.fy * z, z], axis=1) @ T_up[:3, :3].T + T_up[:3, 3]
    ok = pts[:, 2] > 0
    pts = pts[ok]
    px = target.project(pts)
    iu, iv = np.round(px[:, 0]).astype(np.int64), np.round(px[:, 1]).astype(np.int64)
    inside = (iu >= 0) & (iu < target.width) & (iv >= 0) & (iv < target.height)
    flat = iv[inside] * target.width + iu[inside]
    out = np.full(target.width * target.height, np.inf)
    np.minimum.at(out, flat, pts[inside, 2])
    out[~np.isfinite(out)] = 0
    return out.reshape(target.height, target.width).astype(np.float32), target


def registered_by_rotation(depth_K: Intrinsics, color_K: Intrinsics, rotation: int,
                           depth_to_color: np.ndarray | None = None) -> bool:
    """Whether ``register_to_color`` only turns the stored map upright (the same viewpoint and
    grid as the colour camera's, scaled): each upright pixel is then one stored pixel."""
    dK = depth_K.rotated(rotation)
    return depth_to_color is None and _close(dK, color_K.rotated(rotation).scaled(dK.width, dK.height))


def _close(a: Intrinsics, b: Intrinsics, tol_px: float = 0.5) -> bool:
    return (a.width, a.height) == (b.width, b.height) and all(
        abs(x - y) <= tol_px for x, y in ((a.fx, b.fx), (a.fy, b.fy), (a.cx, b.cx), (a.cy, b.cy)))


def remove_flying_pixels(depth: np.ndarray, jump_m: float, passes: int = 2) -> np.ndarray:
    d = depth.copy()
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(passes):
        valid = d > 0
        nearest = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
        bad = valid & (d - nearest > jump_m)
        if not bad.any():
            break
        d[bad] = 0
    return d


def fill_enclosed_holes(depth: np.ndarray, radius: int, max_spread_m: float) -> np.ndarray:
    """Fill hole pixels enclosed by valid depth on all four sides within ``radius`` whose
    surrounding depths agree within ``max_spread_m`` (see the module docstring)."""
    if radius <= 0:
        return depth
    valid = depth > 0
    hole = ~valid
    if not hole.any():
        return depth
    # valid depth within `radius` on each side: a dilation with a one-sided line kernel
    v8 = valid.astype(np.uint8)
    line_h = np.ones((1, radius + 1), np.uint8)
    line_v = np.ones((radius + 1, 1), np.uint8)
    enclosed = hole.copy()
    for kernel, anchor in ((line_h, (0, 0)), (line_h, (radius, 0)), (line_v, (0, 0)), (line_v, (0, radius))):
        reach = cv2.dilate(v8, kernel, anchor=anchor, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        enclosed &= reach > 0
    if not enclosed.any():
        return depth
    size = 2 * radius + 1
    box = (size, size)
    vf = valid.astype(np.float32)
    total = cv2.boxFilter(np.where(valid, depth, 0).astype(np.float32), -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(vf, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    hi = cv2.dilate(np.where(valid, depth, 0).astype(np.float32), np.ones(box, np.uint8))
    lo = cv2.erode(np.where(valid, depth, np.inf).astype(np.float32), np.ones(box, np.uint8))
    ok = enclosed & (count > 0) & (hi - lo <= max_spread_m)
    out = depth.copy()
    out[ok] = total[ok] / count[ok]
    return out


def preprocess(depth: np.ndarray, s: Depth) -> np.ndarray:
    """Range gate, flying-pixel removal, enclosed-hole filling, bilateral filter (metres, 0 = none)."""
    d = np.where(np.isfinite(depth) & (depth >= s.range_m[0]) & (depth <= s.range_m[1]), depth, 0).astype(np.float32)
    d = remove_flying_pixels(d, s.edge_jump_m)
    d = fill_enclosed_holes(d, s.fill_radius_px, s.fill_max_spread_m)
    if s.bilateral_diameter > 1:
        valid = d > 0
        f = cv2.bilateralFilter(d, s.bilateral_diameter, s.bilateral_sigma_m, s.bilateral_sigma_px)
        d = np.where(valid, f, 0).astype(np.float32)
    return d


# how far a preprocessed pixel looks: flying pixels 2 passes x 1 px, hole filling 2 x the fill
# radius (the four-side reach, then the window's mean), the bilateral filter its radius
def _reach_px(s: Depth) -> int:
    return 2 + 2 * max(s.fill_radius_px, 0) + max(s.bilateral_diameter, 0) // 2


def preprocess_box(depth: np.ndarray, s: Depth, box: tuple[int, int, int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """``preprocess`` of the pixels inside ``box`` (x0, y0, x1, y1, exclusive ends) only: the
    map cropped to the box grown by every step's reach (``box_reach``), preprocessed, and cut
    back to the box. Returns the box's depth (y1 - y0, x1 - x0) and its top-left corner
    (x0, y0) after clipping to the map. Equal to ``preprocess(depth, s)[y0:y1, x0:x1]``: every
    step is local (the global short cuts only skip work that would change nothing) and
    OpenCV's float bilateral filter does not depend on the image's value range
    (tests/test_select_frames.py checks both)."""
    h, w = depth.shape
    x0, y0 = max(0, int(box[0])), max(0, int(box[1]))
    x1, y1 = min(w, int(box[2])), min(h, int(box[3]))
    a, b, a1, b1 = box_reach((x0, y0, x1, y1), depth.shape, s)
    d = preprocess(depth[b:b1, a:a1], s)
    return d[y0 - b:y1 - b, x0 - a:x1 - a], (x0, y0)


def box_reach(box: tuple[int, int, int, int], shape: tuple[int, int], s: Depth) -> tuple[int, int, int, int]:
    """The pixels (x0, y0, x1, y1) that ``preprocess_box`` of ``box`` reads in a map of ``shape``."""
    m = _reach_px(s) + 2
    x0, y0, x1, y1 = (int(c) for c in box)
    return max(0, x0 - m), max(0, y0 - m), min(shape[1], x1 + m), min(shape[0], y1 + m)


def landmark_box(points: np.ndarray, shape: tuple[int, int], depth_K: Intrinsics,
                 color_K: Intrinsics) -> tuple[int, int, int, int]:
    """The box (x0, y0, x1, y1) of the depth pixels ``lift`` reads for colour-image points (N, 2)."""
    u, v = _depth_pixels(points, depth_K, color_K)
    u, v = np.clip(u, 0, shape[1] - 1), np.clip(v, 0, shape[0] - 1)
    return int(u.min()) - 1, int(v.min()) - 1, int(u.max()) + 2, int(v.max()) + 2


def filter_blur_px(s: Depth) -> float:
    """Gaussian sigma (depth pixels) with the second moment of ``preprocess``'s bilateral filter
    on skin (depth steps far below its range sigma, so only the spatial kernel acts): OpenCV's
    window is the disc of radius diameter // 2, weighted by the spatial Gaussian. The filter
    rounds a surface as a Gaussian of this sigma does, by ~ sigma^2 / 2 times its Laplacian;
    the fit forward-models that (``fitting.vertex_refine``). 0 without the filter."""
    r = s.bilateral_diameter // 2
    if s.bilateral_diameter <= 1 or r < 1:
        return 0.0
    x, y = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    w = np.exp(-(x ** 2 + y ** 2) / (2 * s.bilateral_sigma_px ** 2)) * (x ** 2 + y ** 2 <= r * r)
    return float(np.sqrt((w * x ** 2).sum() / w.sum()))


def preprocess_near(points: np.ndarray, depth: np.ndarray, s: Depth, depth_K: Intrinsics,
                    color_K: Intrinsics) -> np.ndarray:
    """``preprocess(depth, s)`` where ``lift`` reads the depth of colour-image points (N, 2):
    only their box is preprocessed (a face is a tenth of the map; ``preprocess_box``), the
    rest of the (H, W) map is 0. ``lift(points, <this>, ...)`` equals the whole map's; it reads
    only ``box_reach(landmark_box(...))`` of ``depth``."""
    part, (x0, y0) = preprocess_box(depth, s, landmark_box(points, depth.shape, depth_K, color_K))
    out = np.zeros(depth.shape, np.float32)
    out[y0:y0 + part.shape[0], x0:x0 + part.shape[1]] = part
    return out


def _depth_pixels(points: np.ndarray, depth_K: Intrinsics, color_K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """The depth-grid pixels (u, v) (N,) int of colour-image points (N, 2)."""
    pts = np.asarray(points, np.float64)
    sx, sy = depth_K.width / color_K.width, depth_K.height / color_K.height
    u = np.round((pts[:, 0] + 0.5) * sx - 0.5).astype(np.int64)
    v = np.round((pts[:, 1] + 0.5) * sy - 0.5).astype(np.int64)
    return u, v


def lift(points: np.ndarray, depth: np.ndarray, depth_K: Intrinsics, color_K: Intrinsics,
         max_spread_m: float = 0.01) -> np.ndarray:
    """3D points (N, 3) in the colour camera frame (metres) of colour-image points (N, 2),
    with depth registered to colour (``register_to_color``); NaN where there is no reliable
    depth. The depth at a point is the median of the valid depths of its 3x3 neighbourhood,
    rejected when they spread more than ``max_spread_m`` (a depth edge)."""
    pts = np.asarray(points, np.float64)
    u, v = _depth_pixels(pts, depth_K, color_K)
    h, w = depth.shape
    du, dv = np.meshgrid([-1, 0, 1], [-1, 0, 1])
    uu = np.clip(u[:, None] + du.ravel()[None], 0, w - 1)
    vv = np.clip(v[:, None] + dv.ravel()[None], 0, h - 1)
    z = depth[vv, uu].astype(np.float64)
    z[z <= 0] = np.nan
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(z, axis=1)
            spread = np.nanmax(z, axis=1) - np.nanmin(z, axis=1)
    med[~inside | (spread > max_spread_m)] = np.nan
    if color_K.distortion:
        norm = cv2.undistortPoints(pts.reshape(-1, 1, 2), color_K.matrix, np.asarray(color_K.distortion)).reshape(-1, 2)
    else:
        norm = np.stack([(pts[:, 0] - color_K.cx) / color_K.fx, (pts[:, 1] - color_K.cy) / color_K.fy], axis=1)
    return np.stack([norm[:, 0] * med, norm[:, 1] * med, med], axis=1)


def point_cloud(depth: np.ndarray, K: Intrinsics, mask: np.ndarray | None = None, step: int = 1) -> np.ndarray:
    """(M, 3) camera-frame points of the valid (and ``mask``ed) depth pixels, every ``step``-th."""
    d = depth[::step, ::step]
    v, u = np.nonzero((d > 0) & (mask[::step, ::step] if mask is not None else True))
    z = d[v, u].astype(np.float64)
    u = u * step
    v = v * step
    return np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)


def normals(depth: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(H, W, 3) unit normals of a depth map from central differences of its back-projected
    points, oriented towards the camera; zero where a neighbour has no depth."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth.astype(np.float32)
    P = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    valid = z > 0
    ok = valid.copy()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n *= np.where((n * P).sum(-1, keepdims=True) > 0, -1.0, 1.0)
    n[~ok] = 0
    return n
