"""ICT Face Model import: counts, landmarks, symmetry, regions, bad sources."""

from __future__ import annotations

import io
import tarfile

import numpy as np
import pytest

from hifihead.model import ict

from conftest import shared


def test_counts_and_units(ict_model):
    m = ict_model
    assert m.n_vertices == 26719
    assert m.identity.shape == (100, 26719, 3)
    assert len(m.expression_names) == 57 and m.expressions.shape == (57, 26719, 3)
    assert m.expression_names[:2] == ["browDown_L", "browDown_R"] and "jawOpen" in m.expression_names
    # 25,836 quads and 548 triangles in the source: 2 * 25836 + 548 triangles
    assert len(m.triangles) == 2 * 25836 + 548
    assert m.triangles.max() == m.n_vertices - 1
    # metres: outer eye corners (Multi-PIE 36, 45) of an adult are 8-11 cm apart
    lm = m.landmarks()
    assert 0.08 < np.linalg.norm(lm[36] - lm[45]) < 0.11
    # identity modes are one standard deviation: millimetres to a couple of centimetres
    assert 1e-3 < np.abs(m.identity[0]).max() < 0.05
    assert (m.part_names.index("face") == m.triangle_part[0])


def test_triangulation_keeps_winding(ict_model):
    """Splitting quads keeps the orientation consistent: each interior edge is traversed once
    in each direction, and the front of the face faces forward (+z)."""
    m = ict_model
    t = m.triangles[m.triangle_part == m.part_names.index("face")].astype(np.int64)
    directed = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    keys = directed[:, 0] * m.n_vertices + directed[:, 1]
    assert len(np.unique(keys)) == len(keys), "some edge is traversed twice the same way"
    v = m.mean.astype(np.float64)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    area = np.linalg.norm(n, axis=1)
    near_tip = np.linalg.norm(v[t].mean(1) - m.landmarks()[30], axis=1) < 0.03
    assert (n[near_tip, 2] * area[near_tip]).sum() > 0


def test_landmarks_and_sets(ict_model):
    m = ict_model
    sets = m.vertex_sets
    assert sets["landmarks68"] == ict.LANDMARKS_68
    assert len(sets["face"]) == 9409 and len(sets["face_narrow"]) == 6706
    assert len(sets["eyeball_left"]) == 1570 and len(sets["iris_left"]) == 800
    assert set(sets["jawline_right"]) <= set(sets["jawline_right_extended"])
    lm = m.landmarks()
    # the subject's right (Multi-PIE 36) is at -x, the left (45) at +x; nose tip in front
    assert lm[36, 0] < 0 < lm[45, 0]
    assert lm[30, 2] == pytest.approx(m.mean[sets["face_narrow"], 2].max(), abs=0.01)
    # UDIM: the face lies in tile 0
    face_uv = m.uv[m.triangle_uv[m.triangle_part == m.part_names.index("face")]]
    assert (np.floor(face_uv[..., 0]) == 0).mean() > 0.95


def test_symmetry_map(ict_model):
    """The mirrored mean shape lands on itself; the map is (nearly) an involution."""
    m = ict_model
    residual = np.linalg.norm(m.mirror(m.mean) - m.mean, axis=1)
    face = np.array(m.vertex_sets["face"])
    print(f"mirror residual: face mean {residual[face].mean() * 1e3:.4f} mm, "
          f"all mean {residual.mean() * 1e3:.4f} mm, max {residual.max() * 1e3:.3f} mm")
    assert residual[face].max() < 1e-4       # the face is topologically symmetric
    assert residual.mean() < 1e-5 and residual.max() < 1e-3
    assert (m.symmetry[m.symmetry] == np.arange(m.n_vertices)).mean() > 0.99
    lm = np.array(m.vertex_sets["landmarks68"])
    # Multi-PIE mirror pairs: outer eye corners 36 <-> 45, mouth corners 48 <-> 54, nose tip 30 fixed
    assert m.symmetry[lm[36]] == lm[45] and m.symmetry[lm[48]] == lm[54] and m.symmetry[lm[30]] == lm[30]
    # mirroring a random identity twice gives it back
    s = m.shape(np.random.default_rng(0).standard_normal(100))
    assert np.abs(m.mirror(m.mirror(s)) - s).max() < 1e-3


def test_regions(ict_model):
    r = ict_model.regions
    n = ict_model.n_vertices
    a, b, c, d = (r[k] > 0.5 for k in ("face_A", "back_head_B", "intermediate_C", "overlap_D"))
    assert np.array_equal(d, a & c) and d.sum() > 100
    assert not (a & b).any() and not (b & c).any()
    for name in ("nose", "mouth", "eye_left", "eye_right"):
        w = r[name]
        assert w.shape == (n,) and w.min() >= 0 and w.max() == 1
        assert ((w > 0) & (w < 1)).sum() > 50, f"{name} has no blend band"
        assert not (w[~a] > 0).any(), f"{name} leaks outside the face"
    lm = np.array(ict_model.vertex_sets["landmarks68"])
    assert r["nose"][lm[30]] == 1 and r["mouth"][lm[51]] == 1 and r["eye_left"][lm[45]] == 1
    assert r["nose"][lm[48]] < 1 and r["mouth"][lm[30]] == 0
    # left and right eye regions mirror each other
    assert np.abs(r["eye_left"][ict_model.symmetry] - r["eye_right"]).max() < 1e-2


def test_package_manifest(ict_model):
    m = ict_model
    assert "MIT" in (m.manifest["license"]["name"])
    assert m.manifest["symmetry"]["residual_mm"]["max"] < 1.0
    assert m.manifest["expressions"]["arkit_names"][m.expression_names.index("eyeBlink_L")] == "eyeBlinkLeft"


def _tar(tmp_path, members: dict[str, bytes]):
    p = tmp_path / "fake.tar.gz"
    with tarfile.open(p, "w:gz") as t:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
    return p


def test_bad_sources(run_cli, tmp_path):
    out = tmp_path / "m"
    # not an archive
    junk = tmp_path / "junk.tar.xz"
    junk.write_bytes(b"this is not an archive")
    res = run_cli("model", "import-ict", junk, "--out", out)
    assert res.exit_code == 2 and "junk.tar.xz" in res.output and not out.exists()
    # an archive that is not ICT-FaceKit
    res = run_cli("model", "import-ict", _tar(tmp_path, {"x/README.md": b"hi"}), "--out", out)
    assert res.exit_code == 2 and "not ICT-FaceKit" in res.output and not out.exists()
    # truncated real archive
    src = shared("ict-facekit", "ict-facekit-light.tar.xz")
    cut = tmp_path / "cut.tar.xz"
    cut.write_bytes(src.read_bytes()[: 2_000_000])
    res = run_cli("model", "import-ict", cut, "--out", out)
    assert res.exit_code == 2 and "cut.tar.xz" in res.output and "corrupt" in res.output
    assert not out.exists() and not list(tmp_path.glob(".m.*"))
