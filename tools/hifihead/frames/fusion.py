"""Temporal depth fusion: a selected view's depth combined with its neighbours in time.

A video capture holds ~30 frames a second, and a depth sensor's noise is largely independent
from frame to frame (the simulator's is exactly so), while the head moves little between
neighbouring frames. So each selected view's depth is replaced by a robust average of its
own and that of the ``frames`` frames on either side:

1. registration: point-to-plane ICP (``rigid.icp_refine``) of the view's rigid face region
   (``selection.face_mask``: inside the face outline, without the lower face) onto the
   neighbour's depth, from the identity (the head turns at most a few degrees in 1/15 s).
   A neighbour whose surfaces do not fit closely (fitness under ``min_fitness``, RMS
   point-to-plane distance over ``max_rmse_m``) or that moved beyond ``max_motion_deg`` or
   ``max_motion_m`` (the face's centre) is left out;
2. resampling along the view's rays: each valid view pixel's point is moved into the
   neighbour's camera, the neighbour's depth is interpolated bilinearly there (its four
   pixels valid and within ``max_spread_m``: no interpolation across a depth edge), and the
   neighbour's surface point is moved back; its depth in the view's camera is the sample (the
   two cameras' rays through a surface point are nearly parallel, so the view's noisy depth
   moves the sample off the view's ray by microns: a second such step changed nothing);
3. combination per pixel: the median of the view's own sample and the neighbours' samples,
   then the mean of the samples within ``gate_m`` of that median (a blink, a lip movement or
   a silhouette that moved disagrees by millimetres and drops out). Only pixels with depth in
   the view get depth: the view's holes and silhouette stay as they were.

Frames are preprocessed (``depth.preprocess``) before fusion, like the view itself.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from ..capture.camera import Intrinsics
from . import rigid
from .depth import normals, point_cloud
from .landmarks import Scheme
from .selection import View, face_mask
from .settings import Fusion


def neighbour_indices(index: int, n_frames: int, k: int) -> list[int]:
    """Frame indices within ``k`` of ``index`` (nearest first), inside [0, n_frames)."""
    out = []
    for d in range(1, k + 1):
        out += [i for i in (index - d, index + d) if 0 <= i < n_frames]
    return out


def register(view_depth: np.ndarray, mask: np.ndarray, other: np.ndarray, K: Intrinsics,
             s: Fusion, margin_px: int = 16) -> tuple[np.ndarray, float, float]:
    """Rigid T (4x4) taking the view's camera frame to the other frame's (the head's motion),
    by point-to-plane ICP of the view's ``mask``ed depth onto the other depth (both (H, W) on
    the grid K) inside the mask's bounding box grown by ``margin_px``. Returns T, fitness and
    RMS point-to-plane distance (``rigid.icp_refine``)."""
    if mask.sum() < 200:
        return np.eye(4), 0.0, float("inf")
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    y0, y1 = max(0, rows[0] - margin_px), min(mask.shape[0], rows[-1] + margin_px + 1)
    x0, x1 = max(0, cols[0] - margin_px), min(mask.shape[1], cols[-1] + margin_px + 1)
    Kc = replace(K, cx=K.cx - x0, cy=K.cy - y0, width=x1 - x0, height=y1 - y0)
    crop = other[y0:y1, x0:x1]
    step = max(1, int(round(np.sqrt(mask.sum() / 3000))))     # ~3000 source points
    src = point_cloud(view_depth[y0:y1, x0:x1], Kc, mask[y0:y1, x0:x1], step=step)
    n = normals(crop, Kc)
    ok = np.abs(n).sum(axis=-1) > 0
    dst = point_cloud(crop, Kc, ok)
    if len(src) < 200 or len(dst) < 200:
        return np.eye(4), 0.0, float("inf")
    # from the identity: the head moves little between frames (more iterations changed nothing)
    return rigid.icp_refine(src, dst, n[ok], np.eye(4), s.icp_max_distance_m, iterations=10)


def bilinear(depth: np.ndarray, u: np.ndarray, v: np.ndarray, max_spread_m: float) -> np.ndarray:
    """Depth (M,) interpolated at sub-pixel (u, v) (M,) of ``depth`` (H, W); 0 where one of the
    four pixels has no depth, lies outside or they spread more than ``max_spread_m``."""
    h, w = depth.shape
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 < w - 1) & (v0 < h - 1)
    u0, v0 = np.where(inside, u0, 0), np.where(inside, v0, 0)
    fu, fv = u - u0, v - v0
    c = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]]).astype(np.float64)
    wts = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    ok = inside & (c > 0).all(axis=0) & (c.max(axis=0) - c.min(axis=0) <= max_spread_m)
    return np.where(ok, (c * wts).sum(axis=0), 0.0)


def resample(view_depth: np.ndarray, other: np.ndarray, K: Intrinsics, T: np.ndarray, max_spread_m: float) -> np.ndarray:
    """The other frame's surface along the view's rays: (H, W) depth in the view's camera at the
    view's valid pixels (0 elsewhere and where the other frame has none). T takes the view's
    camera frame to the other's; both maps on the grid K."""
    out = np.zeros(view_depth.shape, np.float64)
    v, u = np.nonzero(view_depth > 0)
    if not len(u):
        return out
    z = view_depth[v, u].astype(np.float64)
    X = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1) @ T[:3, :3].T + T[:3, 3]
    front = X[:, 2] > 1e-6
    w = np.where(front, X[:, 2], 1.0)
    un = np.where(front, K.fx * X[:, 0] / w + K.cx, -1.0)
    vn = np.where(front, K.fy * X[:, 1] / w + K.cy, -1.0)
    zn = bilinear(other, un, vn, max_spread_m)
    good = zn > 0
    Y = np.stack([(un - K.cx) / K.fx * zn, (vn - K.cy) / K.fy * zn, zn], axis=1)[good]
    out[v[good], u[good]] = ((Y - T[:3, 3]) @ T[:3, :3])[:, 2]     # back in the view's camera
    return out


def combine(samples: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Robust per-pixel mean of samples (F, H, W) (0 = none; the first is the view's own): the
    mean of the samples within ``gate_m`` of the pixel's median. Returns depth (H, W) (0 where
    the view has none) and the number of samples averaged (H, W)."""
    has = samples[0] > 0
    s = samples[:, has]                                       # (F, M)
    srt = np.sort(np.where(s > 0, s, np.inf), axis=0)
    k = np.isfinite(srt).sum(axis=0)                          # >= 1: the view's own
    lo = np.take_along_axis(srt, ((k - 1) // 2)[None], axis=0)[0]
    hi = np.take_along_axis(srt, (k // 2)[None], axis=0)[0]
    keep = (s > 0) & (np.abs(s - 0.5 * (lo + hi)) <= gate_m)
    n = keep.sum(axis=0)
    mean = np.where(keep, s, 0).sum(axis=0) / np.maximum(n, 1)
    depth = np.zeros(has.shape, np.float32)
    count = np.zeros(has.shape, np.int64)
    depth[has] = np.where(n > 0, mean, 0.0)
    count[has] = n
    return depth, count


def _neighbour(depth: np.ndarray, K: Intrinsics, mask: np.ndarray, centre: np.ndarray, i: int,
               other: np.ndarray | None, s: Fusion) -> tuple[dict, np.ndarray | None]:
    """One other frame's registration report and, when it is used, its resampled depth."""
    if other is None or other.shape != depth.shape:
        return {"frame": i, "used": False, "why": "no depth"}, None
    T, fitness, rmse = register(depth, mask, other, K, s)
    deg = rigid.rotation_angle_deg(T[:3, :3])
    # motion_mm: of the face's centre
    entry = {"frame": i, "fitness": round(fitness, 4), "rmse_mm": round(rmse * 1e3, 3) if np.isfinite(rmse) else None,
             "motion_deg": round(deg, 3), "motion_mm": round(float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3] - centre)) * 1e3, 3)}
    entry["used"] = bool(fitness >= s.min_fitness and rmse <= s.max_rmse_m and deg <= s.max_motion_deg
                         and entry["motion_mm"] <= s.max_motion_m * 1e3)
    return entry, resample(depth, other, K, T, s.max_spread_m) if entry["used"] else None


def fuse_depth(depth: np.ndarray, K: Intrinsics, mask: np.ndarray, others: list[tuple[int, np.ndarray | None]],
               s: Fusion, map_fn=map) -> tuple[np.ndarray, dict]:
    """A view's depth (H, W) on the grid K fused with other frames' (index, depth (H, W) or None),
    registered on the view's ``mask`` (H, W) bool. Returns the fused depth (H, W) float32 and the
    report: per other frame its registration and whether it was used, the frames used and the
    mean number of samples averaged per valid pixel. ``map_fn`` maps the per-frame registration
    over ``others`` (e.g. a thread pool's map: each frame is independent of the others)."""
    mask = mask & (depth > 0)
    centre = point_cloud(depth, K, mask, step=4).mean(axis=0) if mask.any() else np.zeros(3)
    done = list(map_fn(lambda o: _neighbour(depth, K, mask, centre, o[0], o[1], s), others))
    report = [entry for entry, _ in done]
    stack = [depth.astype(np.float64)] + [sample for _, sample in done if sample is not None]
    fused, n = combine(np.stack(stack), s.gate_m)
    valid = fused > 0
    return fused, {"neighbours": report, "frames_used": 1 + sum(e["used"] for e in report),
                   "samples_per_pixel": round(float(n[valid].mean()), 3) if valid.any() else 0.0,
                   "gate_mm": round(s.gate_m * 1e3, 3)}


def fuse_view(view: View, scheme: Scheme, n_frames: int, load: Callable[[int], np.ndarray | None], s: Fusion,
              map_fn=map) -> dict:
    """Replace ``view.depth`` by its fusion with the ``s.frames`` frames on either side, registered
    on the view's rigid face region; load(i) -> frame i's preprocessed depth on the view's grid
    (None: none). Returns the views.json entry (``fuse_depth``'s report). ``map_fn`` maps the
    loads and the registrations (see ``fuse_depth``)."""
    mask = face_mask(scheme, view.frame.landmarks.points, view.depth_K, view.color_K)
    others = list(map_fn(lambda i: (i, load(i)), neighbour_indices(view.frame.index, n_frames, s.frames)))
    view.depth, report = fuse_depth(view.depth, view.depth_K, mask, others, s, map_fn)
    return report
