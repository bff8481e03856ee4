"""A vectorised numpy triangle rasteriser with a z-buffer (no Open3D, no Python loop over
triangles or pixels).

For the small images and meshes of the fitting stages (a 480x640 view of a 50k-triangle
head, a 512x512 UV layout) it is as fast as building an Embree scene, and it spares a
command the 1-3 s it takes to import Open3D. Pixel (x, y) has its centre at integer
coordinates (OpenCV's convention); a pixel belongs to a triangle when its centre is inside
or on an edge. Every triangle's candidate pixels are generated at once, row by row of its
clipped bounding box (the columns between its edges, solved from its edge functions),
tested with the edge functions, and the nearest candidate per pixel wins.
``orthographic_depth`` and ``perspective_depth`` are depth-only z-buffers (a parallel and a
pinhole projection): spans solved per row and no barycentrics, about twice as fast.
"""

from __future__ import annotations

import numpy as np

from .fragments import Fragments

EDGE_TOL = 1e-6     # a pixel this far outside an edge (in barycentric units) still belongs


def rasterize(xy: np.ndarray, triangles: np.ndarray, width: int, height: int,
              depth: np.ndarray | None = None, max_candidates: int = 40_000_000) -> Fragments:
    """Rasterise triangles given by 2D vertex positions.

    xy: (N, 2) pixel coordinates; triangles: (F, 3) vertex ids; depth: optional (N,) positive
    view depths (z): then the nearest surface wins and barycentrics/depth are perspective-
    correct (1/z interpolates linearly on screen); without it, where triangles overlap one
    of them wins. Triangles with a corner at z <= 0 are skipped.
    """
    tri = np.asarray(triangles, np.int64)
    ids, lo, hi, e = _setup(xy, tri, width, height)
    if depth is not None:
        z = np.asarray(depth, np.float64)
        keep = (z[tri[ids]] > 1e-9).all(axis=1)
        ids, lo, hi, e = ids[keep], lo[keep], hi[keep], e[keep]
    out_tri = np.full(height * width, -1, np.int64)
    out_bary = np.zeros((height * width, 3), np.float32)
    out_depth = np.zeros(height * width, np.float32)
    shape = (height, width)
    # candidates: one pixel wider than the solved spans, so the float32 edge test decides
    row_t, dyr, c0, n = _row_spans(e, lo, hi, widen=1.0)
    row, dxi = _expand(c0, n)
    total = len(row)
    if total > max_candidates:
        raise ValueError(f"rasterize: {total} candidate pixels (triangles far larger than pixels?)")
    if total == 0:
        return Fragments(out_tri.reshape(shape), out_bary.reshape(*shape, 3), out_depth.reshape(shape))
    t, dyi = row_t[row], dyr[row]
    del row

    # the edge functions per candidate, a corner at a time ((e0 dx + e1 dy) + e2 in float32)
    ec = np.ascontiguousarray(e.astype(np.float32).transpose(1, 2, 0))       # (corner, coefficient, F)
    dx, dy = dxi.astype(np.float32), dyi.astype(np.float32)
    lam_k, inside = [], None
    for k in range(3):
        lk = ec[k, 0][t] * dx
        lk += ec[k, 1][t] * dy
        lk += ec[k, 2][t]
        lam_k.append(lk)
        inside = lk >= -EDGE_TOL if inside is None else inside & (lk >= -EDGE_TOL)
    del dx, dy
    inside = np.flatnonzero(inside)
    t = t[inside]
    lam = np.stack([lk[inside] for lk in lam_k], axis=1)                      # (M, 3)
    del lam_k
    base = lo[:, 1] * width + lo[:, 0]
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


def orthographic_depth(xy: np.ndarray, triangles: np.ndarray, width: int, height: int,
                       depth: np.ndarray) -> np.ndarray:
    """(height, width) float64 depth of the nearest surface at each pixel of a parallel
    projection, inf where none: xy (N, 2) pixel coordinates, depth (N,) along the view
    (any sign; depth interpolates linearly on screen). Coverage as ``rasterize``'s, up to
    rounding at edges: the spans are solved, not tested pixel by pixel."""
    tri = np.asarray(triangles, np.int64)
    ids, lo, hi, e = _setup(xy, tri, width, height)
    zbuf = np.full(height * width, np.inf)
    # depth as a plane over the box: d = g0 dx + g1 dy + g2 (the corners' depths weighted
    # by the barycentric edge functions)
    g = np.einsum("fk,fkc->fc", np.asarray(depth, np.float64)[tri[ids]], e)
    row_t, dy, c0, n = _row_spans(e, lo, hi, widen=0.0)
    if len(row_t):
        # per span: its first pixel's index and depth, and the depth step along the row
        slope = g[row_t, 0]
        first = g[row_t, 1] * dy + g[row_t, 2] + slope * c0
        pix0 = (lo[row_t, 1] + dy) * width + lo[row_t, 0] + c0
        # int32 indices where they fit: less memory traffic, a fifth faster on the lid gap's grid
        idx = np.int32 if max(height * width, int(n.sum())) < 2 ** 31 else np.int64
        row = np.repeat(np.arange(len(n), dtype=idx), n)
        i = np.arange(len(row), dtype=idx) - np.repeat((np.cumsum(n) - n).astype(idx), n)
        np.minimum.at(zbuf, pix0.astype(idx)[row] + i, first[row] + slope[row] * i)
    return zbuf.reshape(height, width)


def perspective_depth(xy: np.ndarray, triangles: np.ndarray, width: int, height: int,
                      depth: np.ndarray) -> np.ndarray:
    """(height, width) float64 view depth z of the nearest surface at each pixel of a pinhole
    projection, inf where none: xy (N, 2) pixel coordinates, depth (N,) positive view depths.
    The depth ``rasterize(..., depth=)`` gives (1/z interpolates linearly on screen, so the
    nearest surface is the largest 1/z), without its barycentrics; coverage as
    ``orthographic_depth``'s. Triangles with a corner at z <= 0 are skipped, as there."""
    tri = np.asarray(triangles, np.int64)
    z = np.asarray(depth, np.float64)
    front = z > 1e-9
    tri = tri[front[tri].all(axis=1)]
    # the nearest surface has the largest 1/z: the z-buffer of -1/z, its minimum
    inv = orthographic_depth(xy, tri, width, height, -1.0 / np.where(front, z, 1.0))
    out = np.full(inv.shape, np.inf)
    hit = np.isfinite(inv)
    out[hit] = -1.0 / inv[hit]
    return out


def _setup(xy: np.ndarray, tri: np.ndarray, width: int,
           height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The triangles that may cover pixels of the image: ids (F',), their boxes clipped to
    the image lo, hi (F', 2) int64, and their edge functions e (F', 3, 3) relative to lo:
    corner k's barycentric weight at box offset (dx, dy) is e[k, 0] dx + e[k, 1] dy + e[k, 2]."""
    xy = np.asarray(xy, np.float64)
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo = np.maximum(np.ceil(np.minimum(np.minimum(a, b), c)), 0).astype(np.int64)
    hi = np.minimum(np.floor(np.maximum(np.maximum(a, b), c)), [width - 1, height - 1]).astype(np.int64)
    ids = np.flatnonzero((hi >= lo).all(axis=1) & (np.abs(area) > 1e-12))
    lo, hi = lo[ids], hi[ids]
    # relative to the box corner: small numbers keep float32 exact enough
    A, B, C = (p[ids] - lo for p in (a, b, c))
    inv = 1.0 / area[ids]
    e = np.empty((len(ids), 3, 3))
    for k, (P, Q) in enumerate(((B, C), (C, A), (A, B))):    # corner k's weight: edge opposite it
        e[:, k, 0] = (P[:, 1] - Q[:, 1]) * inv
        e[:, k, 1] = (Q[:, 0] - P[:, 0]) * inv
        e[:, k, 2] = (P[:, 0] * Q[:, 1] - P[:, 1] * Q[:, 0]) * inv
    return ids, lo, hi, e


def _row_spans(e: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               widen: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row of each triangle's box [lo, hi] (F, 2): the columns where all three edge
    functions e (F, 3, 3) are >= -EDGE_TOL, clipped to the box; with ``widen`` > 0 a
    superset for a float32 test of the same functions: ``widen`` pixels wider each side,
    and a nearly horizontal edge (its weight changing < 1e-3 per pixel along the row: the
    float32 test's rounding could move its crossing by pixels) bounds nothing. Returns
    (triangle (R,), dy (R,), first dx (R,), count (R,)) of the rows with pixels, triangle by
    triangle, top to bottom."""
    row_t, dy = _expand(np.zeros(len(e), np.int64), hi[:, 1] - lo[:, 1] + 1)
    x_lo = np.zeros(len(dy))
    x_hi = (hi[:, 0] - lo[:, 0]).astype(np.float64)[row_t]
    empty = np.zeros(len(dy), bool)
    ec = np.ascontiguousarray(e.transpose(1, 2, 0))           # (corner, coefficient, F)
    for k in range(3):
        a = ec[k, 0][row_t]
        b = ec[k, 1][row_t] * dy + ec[k, 2][row_t] + EDGE_TOL     # inside: a dx + b >= 0
        if widen:       # a nearly horizontal edge: the test's rounding decides, so it bounds nothing
            a = np.where(np.abs(a) < 1e-3, 0.0, a)
        else:
            empty |= (a == 0) & (b < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = -b / a
        x_lo = np.where(a > 0, np.maximum(x_lo, bound - widen), x_lo)
        x_hi = np.where(a < 0, np.minimum(x_hi, bound + widen), x_hi)
    c0 = np.ceil(x_lo)
    n = np.where(empty, 0, np.maximum(np.floor(x_hi) - c0 + 1, 0)).astype(np.int64)
    keep = np.flatnonzero(n)
    return row_t[keep], dy[keep], c0[keep].astype(np.int64), n[keep]


def _expand(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For runs (start (R,), count (R,)): each element's run (M,) and value start + i (M,),
    i = 0 .. count - 1 within its run."""
    run = np.repeat(np.arange(len(count)), count)
    return run, np.arange(len(run)) + (start - (np.cumsum(count) - count))[run]
