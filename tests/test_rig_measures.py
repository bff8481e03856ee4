"""The geometric primitives of the rig's measures (hifihead.geometry, render.zbuffer's
orthographic depth) against analytic and brute-force answers; seeded, fast."""

from __future__ import annotations

import numpy as np
import pytest

from hifihead.geometry import overlapping_balls, point_triangle_distance, ray_triangle_t, triangle_balls
from hifihead.render.zbuffer import orthographic_depth, rasterize
from hifihead.rig import measures


def _rows(*points, n=1):
    return [np.tile(np.asarray(p, np.float64), (n, 1)) for p in points]


def test_ray_triangle_hits_inside_misses_outside_behind_and_parallel():
    # triangle in the plane z = 2; rays from the origin towards (x, y, 2) hit at t = 1
    # exactly where (x, y) is inside it (a 2D barycentric test, independent of the ray code)
    rng = np.random.default_rng(0)
    a, b, c = np.array([-1.0, -1.0, 2.0]), np.array([2.0, -0.5, 2.0]), np.array([0.0, 1.5, 2.0])
    xy = rng.uniform(-2, 3, (2000, 2))
    d = np.c_[xy, np.full(len(xy), 2.0)]
    t = ray_triangle_t(np.zeros_like(d), d, *_rows(a, b, c, n=len(d)))
    m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
    uv = np.linalg.solve(m, (xy - a[:2]).T).T
    inside = (uv >= 0).all(1) & (uv.sum(1) <= 1)
    margin = np.minimum(uv.min(1), 1 - uv.sum(1))
    clear = np.abs(margin) > 1e-9
    assert inside.sum() > 200 and (~inside).sum() > 200
    assert (np.isfinite(t[clear]) == inside[clear]).all()
    np.testing.assert_allclose(t[inside], 1.0, atol=1e-12)
    # the other side counts; behind the origin and parallel rays do not
    o = np.array([[0.0, 0.0, 4.0]])
    assert ray_triangle_t(o, np.array([[0.0, 0.0, -1.0]]), *_rows(a, b, c)) == pytest.approx(2.0)
    assert ray_triangle_t(o, np.array([[0.0, 0.0, 1.0]]), *_rows(a, b, c))[0] == np.inf
    assert ray_triangle_t(np.array([[0.0, 0.0, 2.0 - 1e-3]]), np.array([[1.0, 0.0, 0.0]]), *_rows(a, b, c))[0] == np.inf


def test_point_triangle_distance_interior_edge_corner_and_degenerate():
    a, b, c = (np.array(p, np.float64) for p in ([0, 0, 0], [4, 0, 0], [0, 3, 0]))
    points = np.array([[1.0, 1.0, 2.0],      # above the interior: the height
                       [2.0, -3.0, 4.0],     # beyond edge ab: to the edge's line
                       [-3.0, -4.0, 0.0],    # beyond corner a: to the corner
                       [4.0, 3.0, 0.0]])     # beyond the hypotenuse, in the plane
    d = point_triangle_distance(points, *_rows(a, b, c, n=4))
    hyp = abs(3 * 4 + 4 * 3 - 12) / 5.0     # line 3x + 4y = 12
    np.testing.assert_allclose(d, [2.0, 5.0, 5.0, hyp], atol=1e-12)
    # a degenerate triangle (all corners on a line) is the segment between its ends
    seg = point_triangle_distance(np.array([[5.0, 1.0, 0.0]]), *_rows([0, 0, 0], [2, 0, 0], [4, 0, 0]))
    assert seg[0] == pytest.approx(np.hypot(1.0, 1.0))


def test_point_triangle_distance_matches_dense_sampling():
    rng = np.random.default_rng(1)
    n = 300
    tri = rng.standard_normal((n, 3, 3))
    p = rng.standard_normal((n, 3)) * 1.5
    d = point_triangle_distance(p, tri[:, 0], tri[:, 1], tri[:, 2])
    # dense barycentric samples: the true distance is below every sample's and within the
    # sampling's spacing of the closest one
    k = 60
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1))
    keep = i + j <= k
    w = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], 1) / k           # (S, 3)
    samples = np.einsum("sk,nkd->nsd", w, tri)
    brute = np.linalg.norm(samples - p[:, None], axis=2).min(1)
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
    assert (d <= brute + 1e-12).all()
    assert (brute - d <= edge / k).all()


def test_overlapping_balls_equals_brute_force():
    rng = np.random.default_rng(2)
    ca, cb = rng.uniform(0, 10, (400, 3)), rng.uniform(0, 10, (300, 3))
    ra, rb = rng.exponential(0.3, 400), rng.exponential(0.5, 300)     # long tails: both radius classes
    i, j = overlapping_balls(ca, ra, cb, rb)
    dist = np.linalg.norm(ca[:, None] - cb[None], axis=2)
    ref = set(zip(*np.nonzero(dist <= ra[:, None] + rb[None])))
    assert len(ref) > 100 and set(zip(i.tolist(), j.tolist())) == ref and len(i) == len(ref)
    assert len(overlapping_balls(ca[:0], ra[:0], cb, rb)[0]) == 0


def _uv_sphere(radius: float, n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.sin(la) * np.cos(lo), np.sin(la) * np.sin(lo), np.cos(la)], -1).reshape(-1, 3)
    v = radius * np.vstack([ring, [[0, 0, 1], [0, 0, -1]]])
    top, bottom = len(ring), len(ring) + 1
    idx = np.arange(len(ring)).reshape(n_lat - 1, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    quads = [np.stack([idx[:-1], idx[1:], nxt[1:]], -1), np.stack([idx[:-1], nxt[1:], nxt[:-1]], -1)]
    caps = [np.stack([np.full(n_lon, top), idx[0], nxt[0]], -1), np.stack([np.full(n_lon, bottom), nxt[-1], idx[-1]], -1)]
    return v, np.vstack([q.reshape(-1, 3) for q in quads] + caps)


def test_orthographic_depth_of_a_sphere_is_its_silhouette_and_front():
    # a faceted sphere of radius 20 px, viewed along -z: covered inside the inscribed
    # polygon, empty outside the circle, depth = -sqrt(r^2 - x^2 - y^2) up to the facets
    r, n_lat, n_lon = 20.0, 48, 96
    v, tri = _uv_sphere(r, n_lat, n_lon)
    size, c = 50, 24.3
    depth = orthographic_depth(v[:, :2] + c, tri, size, size, -v[:, 2])
    y, x = np.mgrid[:size, :size]
    rho = np.hypot(x - c, y - c)
    facet = r * (1 - np.cos(np.pi / n_lat))                      # sag of a facet, either direction
    inner = rho < r * np.cos(np.pi / n_lon) * np.cos(np.pi / n_lat) - 0.01
    assert np.isfinite(depth[inner]).all() and np.isinf(depth[rho > r + 1e-6]).all()
    front = rho < 0.9 * r
    exact = -np.sqrt(np.maximum(r * r - rho ** 2, 0))
    assert np.abs(depth[front] - exact[front]).max() < 4 * facet
    # nearer surfaces win: the same depths with the back of the sphere removed
    front_only = tri[v[tri, 2].mean(1) > 0]
    np.testing.assert_array_equal(orthographic_depth(v[:, :2] + c, front_only, size, size, -v[:, 2])[front], depth[front])


def test_orthographic_depth_equals_ray_casts_and_rasterize_coverage():
    # random triangles: the z-buffer is the nearest hit of the rays along -z through the
    # pixel centres, and covers the pixels rasterize covers (but for pixels on an edge)
    rng = np.random.default_rng(3)
    v = np.c_[rng.uniform(-3, 27, (90, 2)), rng.uniform(-1, 1, 90)]
    tri = rng.integers(0, 90, (30, 3))
    w, h = 24, 20
    depth = orthographic_depth(v[:, :2], tri, w, h, -v[:, 2])
    y, x = np.mgrid[:h, :w]
    o = np.c_[x.ravel(), y.ravel(), np.full(x.size, 10.0)]
    rays = np.repeat(o, len(tri), axis=0)
    corners = np.tile(v[tri], (len(o), 1, 1))
    t = ray_triangle_t(rays, np.tile([0.0, 0.0, -1.0], (len(rays), 1)), corners[:, 0], corners[:, 1], corners[:, 2])
    ref = (t.reshape(len(o), len(tri)).min(1) - 10.0).reshape(h, w)
    hit = np.isfinite(ref)
    assert hit.sum() > 100 and (np.isfinite(depth) != hit).sum() <= 2
    both = hit & np.isfinite(depth)
    assert np.abs(depth[both] - ref[both]).max() < 1e-9
    r = rasterize(v[:, :2], tri, w, h)
    assert ((r.triangle >= 0) != np.isfinite(depth)).sum() <= 2


def test_rasterize_keeps_every_pixel_of_slivers():
    # long thin triangles near horizontal and vertical: the row spans must not drop pixels
    # the edge test accepts (reference: a point-in-triangle test over the whole image)
    rng = np.random.default_rng(4)
    w = h = 64
    for k in range(40):
        p = rng.uniform(0, 63, (3, 2))
        p[1] = p[0] + [rng.uniform(-60, 60), rng.uniform(-0.5, 0.5)]
        p[2] = p[0] + rng.uniform(-2, 2, 2)
        if k % 2:
            p = p[:, ::-1]
        r = rasterize(p, np.array([[0, 1, 2]]), w, h)
        y, x = np.mgrid[:h, :w]
        q = np.stack([x, y], -1).reshape(-1, 2).astype(np.float64)
        m = np.array([p[1] - p[0], p[2] - p[0]]).T
        if abs(np.linalg.det(m)) < 1e-9:
            continue
        uv = np.linalg.solve(m, (q - p[0]).T).T
        lam = np.c_[1 - uv.sum(1), uv]
        clear_in = (lam > 1e-4).all(1).reshape(h, w)
        clear_out = (lam < -1e-4).any(1).reshape(h, w)
        assert (r.triangle[clear_in] == 0).all() and (r.triangle[clear_out] == -1).all()


def test_crossing_edges_of_two_triangles():
    # a triangle pierced by another: two of the second's edges pass through the first
    v = np.array([[0.0, 0, 0], [4, 0, 0], [0, 4, 0],                 # in z = 0
                  [1, 1, -1], [1, 1, 1], [1.2, 1.3, 0.5],             # crossing z = 0 inside
                  [10, 10, 1], [11, 10, 1], [10, 11, 1]])             # far away
    flat, pierce, far = np.array([[0, 1, 2]]), np.array([[3, 4, 5]]), np.array([[6, 7, 8]])
    assert measures.intersections(v, flat, pierce) == 2
    assert measures.intersections(v, flat, far) == 0
    assert measures.intersections(v, flat, pierce[:0]) == 0


def test_triangle_balls_hold_their_triangles():
    rng = np.random.default_rng(5)
    v = rng.standard_normal((50, 3))
    tri = rng.integers(0, 50, (40, 3))
    centre, radius = triangle_balls(v, tri)
    w = rng.dirichlet(np.ones(3), (40, 200))                          # points on each triangle
    pts = np.einsum("tsk,tkd->tsd", w, v[tri])
    assert (np.linalg.norm(pts - centre[:, None], axis=2) <= radius[:, None] + 1e-12).all()
