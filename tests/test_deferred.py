"""The deferred renderer: visibility, differentiable depth/barycentrics, shading, robustness."""

from __future__ import annotations

import numpy as np
import torch

from hifihead.capture.camera import Intrinsics
from hifihead.render import deferred as D
from hifihead.render import raycast
from hifihead.synth.face_uv import face_triangles


def _camera_mesh(model, yaw_deg=20.0, z=0.45):
    y = np.radians(yaw_deg)
    R = np.diag([1.0, -1.0, -1.0]) @ np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    V = model.mean.astype(np.float64) @ R.T + [0.005, -0.01, z]
    return V, np.asarray(model.triangles)[face_triangles(model)].astype(np.int64)


def test_depth_and_triangles_match_open3d_raycasting(ict_model):
    V, tris = _camera_mesh(ict_model)
    K = Intrinsics(width=160, height=140, fx=300.0, fy=310.0, cx=79.5, cy=72.0)
    intr = torch.tensor([[K.fx, K.fy, K.cx, K.cy]], dtype=torch.float64)
    tid = D.rasterize(V[None], tris, intr, K.height, K.width)
    fr = D.fragments(torch.tensor(V[None]), torch.tensor(tris), intr, tid)
    depth = fr.scatter(fr.depth[:, None])[0, ..., 0].numpy()
    ref = raycast.raycast(V, tris, K)
    both = (ref.depth > 0) & (depth > 0)
    # coverage agrees except on a few silhouette pixels (edge tie-breaking)
    assert np.logical_xor(ref.depth > 0, depth > 0).sum() <= 0.002 * both.sum()
    assert np.abs(depth[both] - ref.depth[both]).max() < 1e-5        # Open3D is float32
    assert (tid[0][both] == ref.triangle[both]).mean() > 0.98
    b = fr.bary.numpy()
    assert b.min() > -1e-6 and np.allclose(b.sum(1), 1.0)


def test_gradients_match_finite_differences():
    torch.manual_seed(0)
    V = torch.tensor([[[-0.05, -0.04, 0.50], [0.06, -0.03, 0.52], [0.0, 0.07, 0.48], [0.07, 0.08, 0.55]]],
                     dtype=torch.float64)
    tris = torch.tensor([[0, 1, 2], [1, 3, 2]])
    intr = torch.tensor([[200.0, 200.0, 31.5, 31.5]], dtype=torch.float64)
    tid = D.rasterize(V, tris.numpy(), intr, 64, 64)
    tex = torch.rand(3, 8, 8, dtype=torch.float64)
    tuv = torch.rand(2, 3, 2, dtype=torch.float64) * 0.8 + 0.1
    sh = D.ambient_sh(1, dtype=torch.float64)
    sh[0, 1:4] = torch.tensor([[0.2, 0.1, 0.0], [0.1, -0.3, 0.2], [-0.1, 0.0, 0.3]], dtype=torch.float64)
    w = torch.rand(64, 64, 3, dtype=torch.float64)

    def f(v, s):
        r = D.render(v, tris, intr, 64, 64, texture=tex, triangle_uv=tuv, sh=s, triangle_id=tid)
        return (r.rgb[0] * w).sum() + (r.depth[0] * w[..., 0]).sum()

    v = V.clone().requires_grad_(True)
    s = sh.clone().requires_grad_(True)
    f(v, s).backward()
    eps = 1e-7
    for i, j in [(0, 0), (1, 2), (2, 1), (3, 0)]:
        dv = torch.zeros_like(V)
        dv[0, i, j] = eps
        fd = (f(V + dv, sh) - f(V - dv, sh)) / (2 * eps)
        assert torch.isclose(v.grad[0, i, j], fd, rtol=1e-4, atol=1e-6), (i, j, v.grad[0, i, j], fd)
    ds = torch.zeros_like(sh)
    ds[0, 2, 1] = 1e-6
    fd = (f(V, sh + ds) - f(V, sh - ds)) / 2e-6
    assert torch.isclose(s.grad[0, 2, 1], fd, rtol=1e-5)


def test_off_image_behind_camera_and_nan_vertices_do_not_crash(ict_model):
    V, tris = _camera_mesh(ict_model, z=0.05)        # the face straddles the near plane
    V = V.copy()
    V[:50] = np.nan
    V[50:100, 2] = -0.3
    V[100:200, 0] += 5.0                               # far off the image
    intr = torch.tensor([[500.0, 500.0, 49.5, 49.5], [500.0, 500.0, 49.5, 49.5]], dtype=torch.float64)
    Vb = torch.tensor(np.stack([V, V + [0, 0, 1.0]]))
    tid = D.rasterize(Vb, tris, intr, 100, 100)
    assert tid.shape == (2, 100, 100) and tid.min() >= -1 and tid.max() < len(tris)
    r = D.render(Vb, torch.tensor(tris), intr, 100, 100, triangle_id=tid)
    assert torch.isfinite(r.depth).all() and torch.isfinite(r.rgb).all()
    assert r.mask[1].any()


def test_views_are_drawn_alone_and_bad_corners_not_at_all(ict_model):
    # a batch gives each view's own picture; a triangle with a corner behind the near plane or
    # NaN is never seen, one far off the image only where it covers it
    V, tris = _camera_mesh(ict_model, z=0.08)
    V = V.copy()
    V[:50] = np.nan
    V[50:100, 2] = -0.3
    V[100:200, 1] += 5.0
    Vb = np.stack([V, V + [0.0, 0.0, 0.4]])
    intr = np.array([[500.0, 500.0, 49.5, 49.5], [400.0, 420.0, 52.0, 47.0]])
    ref = D.rasterize(Vb, tris, intr, 100, 100)
    assert (ref[1] >= 0).sum() > 1000
    for b in range(2):
        np.testing.assert_array_equal(D.rasterize(Vb[b:b + 1], tris, intr[b:b + 1], 100, 100)[0], ref[b])
    # view 0: corners 0-49 NaN, 50-99 behind the camera; view 1 (0.4 m further): only the NaN
    for b, first_good in ((0, 100), (1, 50)):
        bad = np.flatnonzero((tris < first_good).any(axis=1))
        assert not np.isin(ref[b], bad).any()
    assert np.isin(ref[1], np.flatnonzero(((tris >= 50) & (tris < 100)).any(axis=1))).any()


def test_ambient_shading_is_the_albedo_and_texture_convention():
    n = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=1)
    alb = torch.rand(50, 3, dtype=torch.float64)
    view = torch.zeros(50, dtype=torch.long)
    assert torch.allclose(D.shade(alb, n, D.ambient_sh(1, dtype=torch.float64), view), alb)
    # a texel centre (render.uv convention: u = (c + 0.5) / R, v = 1 - (r + 0.5) / R) reads that texel
    tex = torch.arange(3 * 4 * 4, dtype=torch.float64).view(3, 4, 4)
    r, c = 1, 2
    uv = torch.tensor([[(c + 0.5) / 4, 1 - (r + 0.5) / 4]], dtype=torch.float64)
    assert torch.allclose(D.sample_texture(tex, uv)[0], tex[:, r, c])


def test_numpy_sh_basis_is_the_torch_one_bit_for_bit():
    from hifihead.render import sh

    n = np.random.default_rng(0).normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.array_equal(sh.sh_basis(n), D.sh_basis(torch.from_numpy(n)).numpy())
    assert sh.sh_basis(np.array([0.0, 0.0, 1.0]))[0] == 1.0          # H_0 = 1: unit ambient
