"""Synthetic head population: UV rasteriser, shape detail, skin maps, dataset writer and CLI."""

from __future__ import annotations

import shutil

import numpy as np

from hifihead.color import luminance
import pytest

from hifihead import artefacts
from hifihead.render.uv import bake_vertex_attribute, uv_rasterize
from hifihead.synth import anatomy, face_uv, heads, population, skin, spectral

RES = 256          # small maps keep the whole file fast; nothing here depends on 2048


@pytest.fixture(scope="module")
def space(ict_model):
    return face_uv.build_face_uv(ict_model, RES)


@pytest.fixture(scope="module")
def subjects(ict_model, space):
    """Subjects 0-7 of population seed 0: melanin from 0.01 to 0.43 among them."""
    return [population.make_subject(ict_model, space, 0, i) for i in range(8)]


# --- UV rasterisation ------------------------------------------------------------------------

def test_uv_rasterize_two_triangles():
    # the unit square split along its diagonal; a third triangle in UDIM tile 2
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [2.0, 0.0], [2.6, 0.0], [2.0, 0.6]])
    tri = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])
    tid, bary = uv_rasterize(uv, tri, 4)
    assert tid.dtype == np.int32 and bary.shape == (4, 4, 3) and bary.dtype == np.float32
    # row 0 is the top of the texture (v near 1): texel (0, 3) at u 0.875, v 0.875 ...
    # below the diagonal u > v -> triangle 0; above it -> triangle 1
    expect = np.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]])
    off_diagonal = ~np.eye(4, dtype=bool)[:, ::-1]
    assert np.array_equal(tid[off_diagonal], expect[off_diagonal])
    assert set(np.unique(tid[~off_diagonal])) <= {0, 1}
    # barycentrics reproduce the texel centres' UVs
    c = (np.arange(4) + 0.5) / 4
    u, v = np.meshgrid(c, 1 - c)
    rec = np.einsum("hwk,hwkc->hwc", bary, uv[tri[tid]])
    assert np.allclose(rec[..., 0], u, atol=1e-6) and np.allclose(rec[..., 1], v, atol=1e-6)
    assert np.allclose(bary.sum(-1), 1, atol=1e-6) and (bary >= -1e-6).all()
    # a per-vertex attribute linear in u bakes to u
    assert np.allclose(bake_vertex_attribute(uv[:, 0] * 10, tri, tid, bary), 10 * u, atol=1e-5)
    # tile 2 holds only the small triangle: lower left, (u - 2) + v < 0.6
    tid2, bary2 = uv_rasterize(uv, tri, 4, tile=2)
    assert set(np.unique(tid2)) == {-1, 2}
    assert np.array_equal(tid2 == 2, (u + v < 0.6))
    assert (bary2[tid2 < 0] == 0).all()
    # a different, coarse grid: every texel of the face tile is found quickly
    tid3, _ = uv_rasterize(uv, tri, 3)
    assert (tid3 >= 0).all()


def test_face_uv_space(ict_model, space):
    """The face tile's charts cover most of it, positions are millimetres on the mean face."""
    assert 0.9 < space.inside.mean() < 1.0
    assert space.position.shape == (RES, RES, 3)
    mean_mm = ict_model.mean * 1e3
    p = space.position[space.inside]
    assert (p.min(axis=0) >= mean_mm.min(axis=0) - 1e-3).all() and (p.max(axis=0) <= mean_mm.max(axis=0) + 1e-3).all()
    # landmarks land on texels baked at their own 3D position (within a texel's size)
    x, y = np.round(space.landmarks_px).astype(int).T
    err = np.linalg.norm(space.position[y, x] - space.landmarks_mm, axis=1)
    assert np.median(err) < 2 * np.median(space.mm_per_px[space.inside])


# --- shape ------------------------------------------------------------------------------------

def test_subject_is_deterministic(ict_model, space):
    a = population.make_subject(ict_model, space, 7, 3)
    b = population.make_subject(ict_model, space, 7, 3)
    assert np.array_equal(a.shape.vertices, b.shape.vertices)
    assert np.array_equal(a.maps.albedo, b.maps.albedo) and np.array_equal(a.maps.normal, b.maps.normal)
    assert np.array_equal(a.vertex_colors, b.vertex_colors) and a.skin == b.skin and a.eye == b.eye
    c = population.make_subject(ict_model, space, 7, 4)
    assert not np.allclose(a.shape.vertices, c.shape.vertices)
    # the shape and parameters do not depend on the map resolution
    small = face_uv.build_face_uv(ict_model, 64)
    d = population.make_subject(ict_model, small, 7, 3)
    assert np.array_equal(a.shape.vertices, d.shape.vertices) and a.skin == d.skin


def test_detail_is_local_smooth_and_sized(ict_model, subjects):
    m = ict_model
    outside = m.regions["face_A"] < 0.5
    detached = heads.part_vertices(m, heads.DETACHED_PARTS)
    spec = heads.DetailSpec()
    edges, length = heads._edges(m)
    for s in subjects:
        d = np.linalg.norm(s.shape.detail, axis=1)
        assert d[outside].max() == 0.0 and d[detached].max() == 0.0    # no seams, eyes and teeth untouched
        assert 0.8e-3 < s.shape.stats["detail"]["rms_mm"] * 1e-3 < 2.5e-3
        assert d.max() <= len(heads.DETAIL_REGIONS) * spec.max_mm * 1e-3
        for r, f in s.shape.fields.items():
            assert np.abs(f).max() <= spec.max_mm * 1e-3 + 1e-9
            slope = np.abs(f[edges[:, 0]] - f[edges[:, 1]]) / length
            assert slope.max() <= spec.max_slope + 1e-6, r
            assert 0.3 < s.shape.stats["regions"][r]["rms_mm"] < 3.0, r
        # the identity part is what the model would make
        assert np.allclose(s.shape.vertices - s.shape.detail, m.shape(s.shape.identity))


def test_detail_is_not_in_the_basis(ict_model, subjects):
    """Most of the detail is outside the 100-mode identity span: a later 3DMM fit cannot
    reach it (measured: residual RMS 0.5-0.9 mm, 34-57 % of the detail's energy)."""
    for s in subjects:
        u = s.shape.stats["unrepresentable"]
        assert u["rms_mm"] > 0.4 and u["max_mm"] > 1.5 and u["energy_fraction"] > 0.25
    # sanity: an identity combination itself projects to zero residual
    coeffs = np.random.default_rng(0).standard_normal(len(ict_model.identity))
    d = np.tensordot(coeffs, ict_model.identity, axes=1)
    assert np.abs(heads.basis_residual(ict_model, d)).max() < 1e-9


# --- skin -------------------------------------------------------------------------------------

def test_spectral_skin_spans_light_to_dark():
    mel = np.geomspace(0.006, 0.45, 12)
    lum = luminance(spectral.skin_rgb(mel, 0.015))
    assert (np.diff(lum) < 0).all()                        # more melanin, darker
    assert lum[0] > 0.45 and lum[-1] < 0.06
    rgb = spectral.skin_rgb(0.02, 0.015)
    assert rgb[0] > rgb[1] > rgb[2]                        # skin is red > green > blue
    assert spectral.skin_rgb(0.02, 0.1)[0] / spectral.skin_rgb(0.02, 0.1)[1] > rgb[0] / rgb[1]   # blood reddens


def test_population_tones_and_regions(space, subjects):
    a = skin.face_anatomy(space)
    lum = [float(luminance(s.maps.albedo)[space.inside].mean()) for s in subjects]
    assert max(lum) > 0.4 and min(lum) < 0.08 and max(lum) / min(lum) > 5
    lips, cheeks = a.lips > 0.8, (a.cheeks > 0.6) & (a.lips < 0.01)
    forehead = a.forehead > 0.8
    brows = _brow_texels(space)
    for s in subjects:
        alb = s.maps.albedo
        assert alb.dtype == np.float32 and alb.min() >= 0 and alb.max() <= 1
        redness = lambda w: float((alb[w, 0] / alb[w].sum(-1)).mean())      # noqa: E731
        assert redness(lips) > redness(cheeks) + 0.01, s.index
        L = luminance(alb)
        assert L[brows].mean() < 0.95 * L[forehead].mean(), s.index
        # tile 1 (back of head) gets the face map's seam colour
        edge = space.inside & (space.border_mm < 2)
        assert np.allclose(np.median(alb[edge], axis=0), s.skin.base_rgb, rtol=0.15)


def _brow_texels(space):
    yy, xx = np.mgrid[: space.resolution, : space.resolution]
    mask = np.zeros(space.inside.shape, bool)
    r = 3.0 * space.px_per_mm
    for side in (anatomy.RIGHT, anatomy.LEFT):
        for k in anatomy.BROW[side][1:4]:
            x, y = space.landmarks_px[k]
            mask |= (xx - x) ** 2 + (yy - y - 2 * space.px_per_mm) ** 2 < r * r
    return mask


def test_normal_map_is_unit_and_follows_height(space, subjects):
    """The tangent-space normals are unit vectors and are the height's slopes: checked
    against finite differences of the baked mean-shape positions (independent of the
    triangle frames the code uses)."""
    s = subjects[1]
    n, h, p = s.maps.normal, s.maps.height.astype(np.float64), space.position.astype(np.float64)
    assert np.abs(np.linalg.norm(n, axis=-1) - 1).max() < 1e-5
    assert (n[..., 2] > 0).all()
    with np.errstate(invalid="ignore", divide="ignore"):   # degenerate texels off the charts
        pc = (p[1:-1, 2:] - p[1:-1, :-2]) / 2               # dP per column (u)
        pr = (p[2:, 1:-1] - p[:-2, 1:-1]) / 2               # dP per row (-v)
        hc = (h[1:-1, 2:] - h[1:-1, :-2]) / 2
        hr = (h[2:, 1:-1] - h[:-2, 1:-1]) / 2
        t = pc / np.linalg.norm(pc, axis=-1, keepdims=True)
        nrm = np.cross(pc, -pr)
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
        b = np.cross(nrm, t)
        # dh = g_t (dP . T) + g_b (dP . B) for both steps: solve the 2x2 system per texel
        m = np.stack([np.stack([(pc * t).sum(-1), (pc * b).sum(-1)], -1),
                      np.stack([(pr * t).sum(-1), (pr * b).sum(-1)], -1)], -2)
        ok = np.ones(space.inside.shape, bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                ok &= np.roll(np.roll(space.inside, dy, 0), dx, 1)
        ok = ok[1:-1, 1:-1] & (np.abs(np.linalg.det(m)) > 1e-6)
    g = np.linalg.solve(m[ok], np.stack([hc[ok], hr[ok]], -1)[..., None])[..., 0]
    inner = n[1:-1, 1:-1][ok]
    for k in range(2):
        predicted, stored = g[:, k], -inner[:, k] / inner[:, 2]
        assert np.corrcoef(predicted, stored)[0, 1] > 0.97
        assert np.median(np.abs(predicted - stored)) < 0.1 * np.median(np.abs(stored)) + 1e-6


# --- dataset on disk and CLI ------------------------------------------------------------------

def test_cli_end_to_end(run_cli, ict_model_dir, ict_model, tmp_path):
    out = tmp_path / "pop"
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--seed", 5, "--out", out,
                  "--resolution", 128)
    assert res.exit_code == 0, res.output
    index = artefacts.read_json(out / "dataset.json", population.DATASET_FORMAT)
    assert index["n"] == 2 and index["seed"] == 5 and index["resolution"] == 128
    assert [s["path"] for s in index["subjects"]] == ["subjects/0000", "subjects/0001"]
    for entry in index["subjects"]:
        params = artefacts.read_json(out / entry["params"], population.PARAMS_FORMAT)
        mesh = artefacts.read_ply(out / entry["mesh"])
        assert mesh["vertices"].shape == (ict_model.n_vertices, 3) and np.array_equal(mesh["faces"], ict_model.triangles)
        assert mesh["colors"].shape == (ict_model.n_vertices, 3)
        expect = ict_model.shape(params["shape"]["identity"])
        assert np.abs(mesh["vertices"] - expect).max() < 6e-3           # detail only: a few mm
        albedo, normal = artefacts.read_exr(out / entry["albedo"]), artefacts.read_exr(out / entry["normal"])
        assert albedo.shape == normal.shape == (128, 128, 3)
        assert np.abs(np.linalg.norm(normal, axis=-1) - 1).max() < 3e-3  # half floats
        assert artefacts.read_image(out / entry["path"] / "albedo.png").shape == (128, 128, 3)
    # the files are those of the library's subject
    sub = population.make_subject(ict_model, face_uv.build_face_uv(ict_model, 128), 5, 1)
    assert np.allclose(artefacts.read_exr(out / "subjects/0001/albedo.exr"), sub.maps.albedo, atol=2e-3)

    # rerun: everything is there, nothing is rewritten
    stamp = (out / "subjects/0000/albedo.exr").stat().st_mtime_ns
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--seed", 5, "--out", out, "--resolution", 128)
    assert res.exit_code == 0 and "skipped 2" in res.output
    assert (out / "subjects/0000/albedo.exr").stat().st_mtime_ns == stamp

    # a folder holding another population is not mixed into
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--seed", 6, "--out", out, "--resolution", 128)
    assert res.exit_code == 2 and "another --out" in res.output

    # a shard into a fresh folder holding subject 0 already: subject 1 is the same bytes, and
    # the index appears with the last missing subject
    shard = tmp_path / "shards"
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--seed", 5, "--out", shard,
                  "--resolution", 128, "--first", 1, "--count", 1)
    assert res.exit_code == 0 and "1 of 2" in res.output and not (shard / "dataset.json").exists()
    for name in ("params.json", "mesh.ply"):
        assert (shard / "subjects/0001" / name).read_bytes() == (out / "subjects/0001" / name).read_bytes()
    for name in ("albedo.exr", "normal.exr"):           # (EXR headers carry a time stamp)
        a, b = (artefacts.read_exr(root / "subjects/0001" / name) for root in (shard, out))
        assert np.array_equal(a, b)
    shutil.copytree(out / "subjects/0000", shard / "subjects/0000")
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--seed", 5, "--out", shard,
                  "--resolution", 128, "--first", 0, "--count", 1)
    assert res.exit_code == 0 and "skipped 1" in res.output and (shard / "dataset.json").exists()
    assert not list(shard.rglob(".*tmp*"))


def test_bad_input(run_cli, ict_model_dir, tmp_path):
    out = tmp_path / "pop"
    res = run_cli("synth", "heads", "--model", tmp_path / "nope", "--n", 2, "--out", out)
    assert res.exit_code == 2 and "nope" in res.output and not out.exists()
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 0, "--out", out)
    assert res.exit_code == 2 and "at least 1" in res.output and not out.exists()
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--out", out, "--first", 2)
    assert res.exit_code == 2 and "first=2" in res.output
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 2, "--out", out, "--resolution", 8)
    assert res.exit_code == 2 and "resolution" in res.output
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    res = run_cli("synth", "heads", "--model", ict_model_dir, "--n", 1, "--out", blocker / "pop", "--resolution", 64)
    assert res.exit_code == 2 and "cannot write" in res.output and not out.exists()
