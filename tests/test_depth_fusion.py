"""Temporal depth fusion (frames/fusion.py) on ray-cast depth of a face-like surface."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hifihead.capture.camera import Intrinsics
from hifihead.frames import fusion
from hifihead.frames.settings import Fusion
from hifihead.render.raycast import raycast

K = Intrinsics(width=160, height=120, fx=200.0, fy=200.0, cx=79.5, cy=59.5)


def _surface(n: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """A face-like height field (vertices (N, 3) m, triangles (F, 3)) 0.45 m in front of the
    camera: a broad dome, a nose and a brow, which pin down all six rigid degrees of freedom."""
    x, y = np.meshgrid(np.linspace(-0.09, 0.09, n), np.linspace(-0.07, 0.07, n))
    z = (0.45 - 0.03 * np.exp(-(x ** 2 + y ** 2) / (2 * 0.04 ** 2))
         - 0.012 * np.exp(-((x - 0.005) ** 2 + (y - 0.005) ** 2) / (2 * 0.008 ** 2))
         - 0.004 * np.exp(-((y + 0.03) ** 2) / (2 * 0.006 ** 2)))
    V = np.stack([x, y, z], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return V, np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])


def _motion(deg: float, axis, shift_mm) -> np.ndarray:
    """A rigid motion (4x4) turning by ``deg`` about ``axis`` through the surface's centre."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    th = np.radians(deg)
    R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    c = np.array([0.0, 0.0, 0.43])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c - R @ c + np.asarray(shift_mm) * 1e-3
    return T


MOTIONS = {-2: _motion(1.2, (0, 1, 0.2), (1.0, -0.5, 0.8)), -1: _motion(0.6, (1, 0.3, 0), (0.4, 0.2, -0.3)),
           1: _motion(0.5, (0.2, 1, 0), (-0.5, 0.3, 0.2)), 2: _motion(1.0, (1, -1, 0.3), (-0.8, 0.6, 0.5))}


@pytest.fixture(scope="module")
def frames() -> dict[int, np.ndarray]:
    """Exact depth (H, W) of the surface in frame 0 and after each motion (frame index -> depth)."""
    V, F = _surface()
    out = {0: raycast(V.astype(np.float32), F, K).depth.reshape(K.height, K.width)}
    for i, T in MOTIONS.items():
        out[i] = raycast((V @ T[:3, :3].T + T[:3, 3]).astype(np.float32), F, K).depth.reshape(K.height, K.width)
    return {i: np.where(np.isfinite(d), d, 0).astype(np.float32) for i, d in out.items()}


def _interior(depth: np.ndarray, margin: int = 8) -> np.ndarray:
    m = np.zeros(depth.shape, bool)
    m[margin:-margin, margin:-margin] = True
    return m & (depth > 0)


def _noisy(d: np.ndarray, sigma_m: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.where(d > 0, d + sigma_m * rng.standard_normal(d.shape), 0).astype(np.float32)


def test_neighbours_are_nearest_first_and_inside_the_capture():
    assert fusion.neighbour_indices(10, 240, 2) == [9, 11, 8, 12]
    assert fusion.neighbour_indices(0, 240, 2) == [1, 2]
    assert fusion.neighbour_indices(239, 240, 1) == [238]


def test_registration_and_resampling_recover_a_neighbour_exactly(frames):
    s = Fusion()
    mask = _interior(frames[0], 20)
    for i, T_true in MOTIONS.items():
        T, fitness, rmse = fusion.register(frames[0], mask, frames[i], K, s)
        p = np.array([0.0, 0.0, 0.43])
        err_mm = np.linalg.norm((T[:3, :3] @ p + T[:3, 3]) - (T_true[:3, :3] @ p + T_true[:3, 3])) * 1e3
        assert err_mm < 0.03 and fitness > 0.95 and rmse < 3e-5       # achieved <= 0.008 mm, rmse <= 0.011 mm
        # the neighbour's surface along the view's rays is the view's own depth
        r = fusion.resample(frames[0], frames[i], K, T_true, s.max_spread_m)
        ok = _interior(frames[0]) & (r > 0)
        assert ok.sum() > 0.9 * _interior(frames[0]).sum()
        assert np.percentile(np.abs(r - frames[0])[ok], 90) < 5e-5  # achieved <= 0.021 mm (bilinear, 2 mm grid)


def test_fusion_averages_independent_noise_and_keeps_the_views_holes(frames):
    s = Fusion(frames=2)
    sigma = 0.0005
    view = _noisy(frames[0], sigma, 0)
    view[60:64, 70:74] = 0                                         # a hole stays a hole
    others = [(i, _noisy(frames[i], sigma, 10 + i)) for i in (-1, 1, -2, 2)]
    fused, rep = fusion.fuse_depth(view, K, _interior(frames[0], 20), others, s)
    inner = _interior(frames[0], 12) & (view > 0)
    before = np.sqrt(np.mean((view - frames[0])[inner] ** 2))
    after = np.sqrt(np.mean((fused - frames[0])[inner] ** 2))
    assert rep["frames_used"] == 5 and all(e["used"] for e in rep["neighbours"])
    assert after < 0.6 * before                                    # achieved 0.38 (1 / sqrt 5 = 0.45)
    assert (fused[60:64, 70:74] == 0).all() and ((fused > 0) == (view > 0)).all()


def test_a_local_change_in_one_neighbour_is_gated_out(frames):
    """A blink: one neighbour's eye region 4 mm off; the fused depth there stays the others'."""
    s = Fusion(frames=2)
    sigma = 0.0003
    view = _noisy(frames[0], sigma, 1)
    others = [(i, _noisy(frames[i], sigma, 20 + i)) for i in (-1, 1, -2, 2)]
    blink = np.zeros(view.shape, bool)
    blink[40:55, 50:70] = True
    others[0] = (-1, np.where(blink & (others[0][1] > 0), others[0][1] - 0.004, others[0][1]).astype(np.float32))
    fused, _ = fusion.fuse_depth(view, K, _interior(frames[0], 20) & ~blink, others, s)
    err = np.abs(fused - frames[0])[blink & (view > 0)]
    assert np.sqrt(np.mean(err ** 2)) < 0.7 * sigma                  # achieved 0.41 sigma
    plain, _ = fusion.fuse_depth(view, K, _interior(frames[0], 20) & ~blink, others, dataclasses.replace(s, gate_m=1.0))
    assert np.sqrt(np.mean((plain - frames[0])[blink & (view > 0)] ** 2)) > 0.0006   # the plain mean: 0.8 mm off


def test_a_neighbour_that_does_not_fit_is_left_out(frames):
    s = Fusion(frames=1)
    view = frames[0]
    u = np.arange(K.width)[None, :]
    rippled = np.where(frames[1] > 0, frames[1] + 0.006 * np.sin(u / 8.0), 0).astype(np.float32)   # another surface
    shifted = np.roll(frames[1], 25, axis=1)                       # the surface, 5 cm to the side
    shifted[:, :25] = 0
    fused, rep = fusion.fuse_depth(view, K, _interior(view, 20), [(1, rippled), (2, shifted), (-1, None)], s)
    assert rep["frames_used"] == 1 and not any(e["used"] for e in rep["neighbours"])
    assert rep["neighbours"][1]["motion_mm"] > 40                   # ICP found it, the motion gate drops it
    assert rep["neighbours"][2] == {"frame": -1, "used": False, "why": "no depth"}
    assert np.array_equal(fused, view)


def test_combine_is_the_gated_mean_around_the_median():
    s = np.zeros((5, 1, 3))
    s[:, 0, 0] = [0.450, 0.451, 0.449, 0.460, 0.450]               # one outlier
    s[:, 0, 1] = [0.0, 0.4, 0.4, 0.4, 0.4]                          # the view has none
    s[:, 0, 2] = [0.5, 0, 0, 0, 0]                                  # only the view
    d, n = fusion.combine(s, 0.0015)
    assert d[0, 0] == pytest.approx(0.450, abs=1e-6) and n[0, 0] == 4
    assert d[0, 1] == 0 and n[0, 1] == 0
    assert d[0, 2] == pytest.approx(0.5) and n[0, 2] == 1


def test_settings_round_trip():
    f = dataclasses.replace(Fusion(), frames=3, gate_m=0.002)
    from hifihead.frames.settings import Settings
    s = Settings.from_mapping({"fusion": {"frames": 3, "gate_m": 0.002}})
    assert s.fusion == f


def test_nearest_points_are_the_k_d_trees_of_scipy():
    # the ICP's nearest neighbours (hifihead.geometry.NearestPoints, OpenCV's exact k-d tree)
    from scipy.spatial import cKDTree

    from hifihead.geometry import NearestPoints

    V, _ = _surface(90)
    rng = np.random.default_rng(3)
    q = V[rng.choice(len(V), 3000)] + rng.normal(0, 0.002, (3000, 3))
    for bound in (np.inf, 0.003):
        d, j = NearestPoints(V).query(q, distance_upper_bound=bound)
        d0, j0 = cKDTree(V).query(q, distance_upper_bound=bound)
        assert np.array_equal(j, j0) and np.array_equal(np.isinf(d), np.isinf(d0))
        assert np.allclose(d[np.isfinite(d)], d0[np.isfinite(d0)], rtol=0, atol=1e-12)
    assert 0 < np.isinf(d).sum() < len(q)                            # the bound was in force
    d, j = NearestPoints(V).query(np.zeros((0, 3)))
    assert d.shape == j.shape == (0,)


def test_within_a_distance_is_the_closest_points_verdict():
    # Surface.within (depth_surface.crop_near's test) decides by the nearest corner where that
    # settles it: the same verdicts as the closest-point query, also with degenerate triangles
    # (Open3D returns a point and a segment, ignores a segment written [a, a, b]) and a vertex
    # no triangle uses
    from hifihead.register.surface import Surface

    V, T = _surface(60)
    extra = np.array([[0.0, 0.0, 0.40], [0.0, 0.0, 0.47], [0.02, 0.0, 0.38], [-0.02, 0.0, 0.38], [-0.03, 0.0, 0.37]])
    n = len(V)
    V = np.vstack([V, extra])                                            # n: used by no triangle
    T = np.vstack([T, [[n + 1, n + 1, 0], [n + 2, n + 2, n + 2], [n + 3, n + 3, n + 4]]])
    rng = np.random.default_rng(5)
    q = V[rng.choice(n, 20000)] + rng.normal(0, 0.012, (20000, 3))
    q = np.vstack([q, extra + 1e-4, extra + 0.003])
    s = Surface(V, T)
    for d in (0.002, 0.01, 0.02):
        got = s.within(q, d)
        assert np.array_equal(got, s.closest(q).distance <= d)
        assert 0 < got.sum() < len(q)
    assert s.within(np.zeros((0, 3)), 0.01).shape == (0,)


def test_vertex_normals_sum_the_corners_as_add_at_did():
    # geometry.vertex_normals accumulates by bincount: the values np.add.at's loop gave
    from hifihead.geometry import vertex_normals

    V, T = _surface(50)
    T = np.random.default_rng(2).permutation(T)
    n = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    acc = np.zeros_like(V)
    for k in range(3):
        np.add.at(acc, T[:, k], n)
    want = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-30)
    assert np.array_equal(vertex_normals(V, T), want)
    assert np.array_equal(vertex_normals(np.vstack([V, [[1.0, 1.0, 1.0]]]), T)[-1], np.zeros(3))
