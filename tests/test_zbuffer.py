"""The numpy z-buffer rasteriser (render.zbuffer) against Open3D ray casting, and the fit-init
helpers that replace slower equivalents."""

from __future__ import annotations

import numpy as np

from hifihead.capture.camera import Intrinsics
from hifihead.render.zbuffer import perspective_depth, rasterize


def test_single_triangles_coverage_barycentrics_and_occlusion():
    xy = np.array([[2.2, 1.7], [17.6, 3.1], [6.3, 14.8], [-1.0, -1.0], [45.0, -1.0], [-1.0, 45.0]])
    # triangle 0 at depth 1 in front of the big triangle 1 at depth 2
    z = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    r = rasterize(xy, np.array([[0, 1, 2], [3, 4, 5]]), 20, 20, depth=z)
    yy, xx = np.mgrid[:20, :20]
    sel = r.triangle == 0
    # barycentrics reproduce the pixel centres; pixels of triangle 0 are all inside it
    rec = np.einsum("hwk,kd->hwd", r.bary, xy[:3])
    np.testing.assert_allclose(rec[sel], np.stack([xx, yy], -1)[sel], atol=1e-4)
    area = 0.5 * abs((xy[1, 0] - xy[0, 0]) * (xy[2, 1] - xy[0, 1]) - (xy[1, 1] - xy[0, 1]) * (xy[2, 0] - xy[0, 0]))
    assert abs(sel.sum() - area) < 0.15 * area
    np.testing.assert_allclose(r.depth[sel], 1.0, atol=1e-6)
    np.testing.assert_allclose(r.depth[r.triangle == 1], 2.0, atol=1e-6)
    # swap the depths: the big one hides the small one where they overlap
    r2 = rasterize(xy, np.array([[0, 1, 2], [3, 4, 5]]), 20, 20, depth=z[::-1].copy())
    assert not (r2.triangle == 0).any()
    assert (r.mask == r2.mask).all()


def test_matches_open3d_ray_casting_on_the_head(ict_model):
    from hifihead.render.raycast import raycast

    K = Intrinsics(fx=600.0, fy=600.0, cx=159.5, cy=199.5, width=320, height=400)
    a = np.radians(25.0)
    R = np.diag([1.0, -1.0, -1.0]) @ np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    mean = np.asarray(ict_model.mean, np.float64)
    V = (mean - mean.mean(0)) @ R.T + [0.0, 0.0, 0.45]
    ref = raycast(V, ict_model.triangles, K)
    xy = np.stack([K.fx * V[:, 0] / V[:, 2] + K.cx, K.fy * V[:, 1] / V[:, 2] + K.cy], axis=1)
    ours = rasterize(xy, ict_model.triangles, K.width, K.height, depth=V[:, 2])
    assert ref.mask.sum() > 20000
    assert (ours.mask != ref.mask).sum() <= 0.001 * ref.mask.sum()
    both = ours.mask & ref.mask
    assert (ours.triangle[both] == ref.triangle[both]).mean() > 0.999
    assert np.abs(ours.depth[both] - ref.depth[both]).max() < 1e-4


def test_perspective_depth_is_rasterizes_depth_on_the_head(ict_model):
    # the depth-only z-buffer of the views' visibility: rasterize's coverage and nearest depth
    # (to its float32 barycentrics' rounding); a corner behind the camera drops the triangle
    K = Intrinsics(fx=600.0, fy=600.0, cx=159.5, cy=199.5, width=320, height=400)
    a = np.radians(-35.0)
    R = np.diag([1.0, -1.0, -1.0]) @ np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    mean = np.asarray(ict_model.mean, np.float64)
    V = (mean - mean.mean(0)) @ R.T + [0.0, 0.0, 0.45]
    xy = np.stack([K.fx * V[:, 0] / V[:, 2] + K.cx, K.fy * V[:, 1] / V[:, 2] + K.cy], axis=1)
    ref = rasterize(xy, ict_model.triangles, K.width, K.height, depth=V[:, 2])
    z = perspective_depth(xy, ict_model.triangles, K.width, K.height, V[:, 2])
    hit = np.isfinite(z)
    assert ref.mask.sum() > 20000
    assert (hit != ref.mask).sum() <= 0.0005 * ref.mask.sum()
    both = hit & ref.mask
    assert np.abs(z[both] - ref.depth[both]).max() < 2e-5
    assert (z[~hit] == np.inf).all()
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    xy2 = np.array([[1.0, 1.0], [15.0, 1.0], [1.0, 15.0], [2.0, 2.0], [18.0, 2.0], [2.0, 18.0]])
    z2 = perspective_depth(xy2, tri, 20, 20, np.array([1.0, 1.0, 1.0, 0.5, 0.5, -0.5]))
    np.testing.assert_allclose(z2[np.isfinite(z2)], 1.0)
    assert np.isfinite(z2).sum() == (rasterize(xy2, tri[:1], 20, 20).triangle == 0).sum()


def test_uv_layout_matches_open3d(ict_model):
    from hifihead.render.uv import uv_rasterize, uv_rasterize_numpy

    ft = ict_model.face_triangles()
    tid_ref, bary_ref = uv_rasterize(ict_model.uv, ict_model.triangle_uv[ft], 128)
    tid, bary = uv_rasterize_numpy(ict_model.uv, ict_model.triangle_uv[ft], 128)
    assert ((tid >= 0) != (tid_ref >= 0)).sum() <= 2
    same = (tid == tid_ref) & (tid >= 0)
    assert same.sum() > 0.999 * (tid_ref >= 0).sum()
    np.testing.assert_allclose(bary[same], bary_ref[same], atol=1e-4)
    c = np.random.default_rng(0).normal(size=40)
    ref = ict_model.mean + np.tensordot(c, np.asarray(ict_model.identity[:40], np.float64), axes=1)
    np.testing.assert_allclose(ict_model.shape(c), ref, atol=1e-7)
