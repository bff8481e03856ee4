"""A vectorised numpy triangle rasteriser with a z-buffer (no Open3D, no Python loop over
triangles or pixels).

For the small images and meshes of the fitting stages (a 480x640 view of a 50k-triangle
head, a 512x512 UV layout) it is as fast as building an Embree scene, and it spares a
command the 1-3 s it takes to import Open3D. Pixel (x, y) has its centre at integer
coordinates (OpenCV's convention); a pixel belongs to a triangle when its centre is inside
or on an edge. Every triangle's candidate pixels (its clipped bounding box) are generated at
once, tested with edge functions, and the nearest candidate per pixel wins.
"""

from __future__ import annotations

import numpy as np

from .fragments import Fragments


def rasterize(xy: np.ndarray, triangles: np.ndarray, width: int, height: int,
              depth: np.ndarray | None = None, max_candidates: int = 40_000_000) -> Fragments:
    """Rasterise triangles given by 2D vertex positions.

    xy: (N, 2) pixel coordinates; triangles: (F, 3) vertex ids; depth: optional (N,) positive
    view depths (z): then the nearest surface wins and barycentrics/depth are perspective-
    correct (1/z interpolates linearly on screen); without it, where triangles overlap one
    of them wins. Triangles with a corner at z <= 0 are skipped.
    """
    xy = np.asarray(xy, np.float64)
    tri = np.asarray(triangles, np.int64)
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo = np.maximum(np.ceil(np.minimum(np.minimum(a, b), c)), 0).astype(np.int64)
    hi = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)), [width - 1, height - 1]).astype(np.int64)
    ok = (hi >= lo).all(axis=1) & (np.abs(area) > 1e-12)
    if depth is not None:
        z = np.asarray(depth, np.float64)
        ok &= (z[tri] > 1e-9).all(axis=1)
    ids = np.flatnonzero(ok)
    out_tri = np.full(height * width, -1, np.int64)
    out_bary = np.zeros((height * width, 3), np.float32)
    out_depth = np.zeros(height * width, np.float32)
    shape = (height, width)
    bw = (hi[ids, 0] - lo[ids, 0] + 1).astype(np.int32)
    n = bw * (hi[ids, 1] - lo[ids, 1] + 1).astype(np.int32)
    total = int(n.sum())
    if total > max_candidates:
        raise ValueError(f"rasterize: {total} candidate pixels (triangles far larger than pixels?)")
    if total == 0:
        return Fragments(out_tri.reshape(shape), out_bary.reshape(*shape, 3), out_depth.reshape(shape))

    # per triangle: the three edge functions as planes in (x, y), relative to the box corner
    # (small numbers keep float32 exact enough): l_k = e[k, 0] dx + e[k, 1] dy + e[k, 2]
    A, B, C = (p[ids] - lo[ids] for p in (a, b, c))
    inv = 1.0 / area[ids]
    e = np.empty((len(ids), 3, 3))
    for k, (P, Q) in enumerate(((B, C), (C, A), (A, B))):    # corner k's weight: edge opposite it
        e[:, k, 0] = (P[:, 1] - Q[:, 1]) * inv
        e[:, k, 1] = (Q[:, 0] - P[:, 0]) * inv
        e[:, k, 2] = (P[:, 0] * Q[:, 1] - P[:, 1] * Q[:, 0]) * inv
    e = e.astype(np.float32)

    # every triangle's bounding-box pixels at once
    t = np.repeat(np.arange(len(ids), dtype=np.int32), n)                    # candidate -> box
    k = np.arange(total, dtype=np.int32) - np.repeat((np.cumsum(n) - n).astype(np.int32), n)
    bwr = bw[t]
    dyi = k // bwr
    dxi = k - dyi * bwr
    del k, bwr
    et = e[t]                                                                  # (M, 3, 3)
    dx, dy = dxi.astype(np.float32)[:, None], dyi.astype(np.float32)[:, None]
    lam = et[:, :, 0] * dx + et[:, :, 1] * dy + et[:, :, 2]                    # (M, 3)
    del et, dx, dy
    inside = np.flatnonzero((lam >= -1e-6).all(axis=1))
    t, lam = t[inside], lam[inside]
    base = lo[ids, 1] * width + lo[ids, 0]
    pix = base[t] + dyi[inside].astype(np.int64) * width + dxi[inside]
    del dxi, dyi
    if depth is not None:
        w = lam.astype(np.float64) / z[tri[ids[t]]]                            # perspective-correct
        zc = 1.0 / w.sum(axis=1)
        lam = w * zc[:, None]
        zbuf = np.full(height * width, np.inf)
        np.minimum.at(zbuf, pix, zc)
        cand = np.flatnonzero(zc <= zbuf[pix])               # the nearest candidates of each pixel
    else:
        zc = np.zeros(len(pix))
        cand = np.arange(len(pix))
    pick = np.full(height * width, -1, np.int64)
    np.maximum.at(pick, pix[cand], cand)                     # one winner per pixel (ties: the last)
    win = pick[pick >= 0]
    pix, t = pix[win], t[win]
    out_depth[pix] = zc[win]
    out_tri[pix] = ids[t]
    out_bary[pix] = lam[win]
    return Fragments(out_tri.reshape(shape), out_bary.reshape(*shape, 3), out_depth.reshape(shape))
