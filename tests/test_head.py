"""complete-head and head-textures: head model PCA, completion, eyes, teeth, iris, tiles, the CLIs and
their errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hifihead import artefacts
from hifihead.color import srgb_encode
from hifihead.head import accessories, complete, iris, model as head_model


@pytest.fixture(scope="module")
def population(ict_model_dir, tmp_path_factory):
    from hifihead.synth import population as pop

    out = tmp_path_factory.mktemp("pop") / "heads"
    pop.generate(ict_model_dir, out, n=6, seed=3, resolution=64)
    return out


@pytest.fixture(scope="module")
def head_dir(ict_model, population, tmp_path_factory):
    out = tmp_path_factory.mktemp("hm") / "head"
    head_model.save(out, head_model.build(ict_model, population, None, 512, seed=0))
    return out


@pytest.fixture(scope="module")
def fitted(ict_model):
    """A fitted-looking head: 20 random identity coefficients (seeded)."""
    c = np.random.default_rng(5).normal(0, 1, 20)
    return c, ict_model.shape(c)


def test_head_model_spans_its_population(ict_model, population, head_dir):
    hm = head_model.load(head_dir, ict_model)
    assert hm.n_components == 5 and hm.basis.shape[1:] == (len(hm.vertices), 3)
    assert np.all(np.diff(hm.variance) <= 0)
    v = artefacts.read_ply(population / "subjects" / "0002" / "mesh.ply")["vertices"].astype(np.float64)
    c = complete.regress(hm, v[hm.vertices], np.ones(len(hm.vertices)), 1e-9)
    fit = hm.mean + np.tensordot(c, hm.basis, axes=1)
    assert np.abs(fit - v[hm.vertices]).max() < 1e-5          # a training head is in the span


def test_completion_keeps_the_face_and_joins_smoothly(ict_model, population, head_dir):
    hm = head_model.load(head_dir, ict_model)
    head = artefacts.read_ply(population / "subjects" / "0001" / "mesh.ply")["vertices"].astype(np.float64)
    a = ict_model.regions["face_A"] > 0
    # a fitted face the head model cannot follow exactly: the whole face 2 mm forward
    face = head.copy()
    face[a, 2] += 0.002
    done = complete.complete(ict_model, hm, face)
    assert np.array_equal(done.vertices[a], face[a])
    joined = complete.seam_angle_deg(ict_model, done.vertices)
    # no crease: the border's largest dihedral angle stays within 3 deg of the head's own
    assert joined < complete.seam_angle_deg(ict_model, head) + 3
    # without the biharmonic join the regressed shape leaves a step at the border
    b = hm.vertices
    raw = face.copy()
    raw[b] = hm.mean + np.tensordot(done.coefficients, hm.basis, axes=1)
    raw[a] = face[a]
    assert complete.seam_angle_deg(ict_model, raw) > joined + 5


def test_eyes_clear_the_lids_and_the_test_can_fail(ict_model, fitted):
    _, head = fitted
    for side in ("left", "right"):
        placed, eye = accessories.place_eye(ict_model, head, side)
        assert eye.penetration_mm["neutral"] <= 0.2 and eye.penetration_mm["blink"] <= 0.2
        assert 0.010 < eye.radius_m < 0.016
        # 3 mm forward the eyeball pierces the closed lids
        axis = eye.transform[:3, 2] / np.linalg.norm(eye.transform[:3, 2])
        blink = head + np.asarray(ict_model.expressions[ict_model.expression_names.index(
            f"eyeBlink_{'L' if side == 'left' else 'R'}")])
        tri = accessories.skin_triangles(ict_model, eye.centre, eye.radius_m + 0.006, blink)
        depth = accessories.outside_depth(eye.centre + 0.003 * axis, axis, placed + 0.003 * axis, blink, tri)
        assert depth.max() > 0.001


def test_teeth_inside_lips_with_a_jaw_pivot(ict_model, fitted):
    _, head = fitted
    out, teeth = accessories.place_teeth(ict_model, head)
    assert teeth.outside == 0
    idx = np.asarray(ict_model.vertex_sets["teeth"])
    lower = teeth.jaw_weight[idx] > 0.5
    assert 0.3 < lower.mean() < 0.7                             # about half the teeth are lower
    # the pivot lies behind and above the lower incisors (towards the ears)
    assert teeth.pivot[2] < out[idx[lower]][:, 2].max() - 0.05
    # pushed 8 mm forward, front teeth are outside the lips
    origin = out[idx].mean(0)
    lips = accessories.skin_triangles(ict_model, origin, 0.06, head)
    assert (accessories.outside_depth(origin, np.array([0, 0, 1.0]), out[idx] + [0, 0, 0.008], head, lips) > 0).sum() > 10


def test_iris_colour_and_radius_from_a_drawn_eye():
    img = np.full((200, 300, 3), 200, np.uint8)
    colour = np.array([0.10, 0.15, 0.07])
    pts = np.zeros((478, 2))
    for k, cx in ((468, 100.0), (473, 200.0)):
        cv2.circle(img, (int(cx), 100), 12, tuple(int(c) for c in np.round(srgb_encode(colour) * 255)), -1)
        pts[k] = (cx, 100)
        pts[k + 1:k + 5] = [(cx + 12, 100), (cx, 88), (cx - 12, 100), (cx, 112)]
    sh = np.zeros(27)
    sh[[0, 9, 18]] = 0.5                                        # half-intensity ambient light
    est = iris.estimate(img, pts, 600.0, np.array([0.5, 0.5]), sh, np.array([0, 0, -1.0]), "test")
    assert abs(est.radius_mm - 12 * 0.5 / 600 * 1e3) < 0.1
    assert np.allclose(est.colour_linear, np.minimum(2 * colour, 1), rtol=0.06)


def _inputs(ict_model, ict_model_dir, fitted, tmp_path, maps_px=64):
    """views, optimize and maps folders of a synthetic fit (one front view)."""
    coeffs, head = fitted
    views, opt, maps = tmp_path / "views", tmp_path / "optimize", tmp_path / "maps"
    for d in (views / "front", opt, maps):
        d.mkdir(parents=True)
    m2c = np.diag([1.0, -1.0, -1.0, 1.0])
    m2c[2, 3] = 0.5
    img = np.full((480, 360, 3), 180, np.uint8)
    pts = np.zeros((478, 2))
    for k, cx in ((468, 150.0), (473, 210.0)):
        cv2.circle(img, (int(cx), 200), 7, (60, 40, 30), -1)
        pts[k], pts[k + 1:k + 5] = (cx, 200), [(cx + 7, 200), (cx, 193), (cx - 7, 200), (cx, 207)]
    artefacts.write_image(views / "front" / "color.png", img)
    artefacts.write_json(views / "views.json", {"format": "hifihead.views/1", "views": [
        {"group": "front", "frame": 3, "color": "front/color.png",
         "color_intrinsics": {"width": 360, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 180.0, "cy": 240.0},
         "landmarks": {"scheme": "mediapipe478", "points2d": pts.tolist()}}]})
    sh = np.zeros(27)
    sh[[0, 9, 18]] = 1.0
    artefacts.write_json(opt / "optimize.json", {
        "format": "hifihead.optimize/1", "reference": {"group": "front", "frame": 3, "camera": "upright"},
        "shape": {"identity": coeffs.tolist()},
        "views_used": [{"group": "front", "frame": 3, "model_to_camera": m2c.ravel().tolist(), "sh": sh.tolist()}]})
    artefacts.write_ply(opt / "mesh.ply", head, ict_model.triangles)
    alb = cv2.resize(artefacts.read_exr(ict_model_dir.parent / "albedo.exr"), (maps_px, maps_px)) \
        if (ict_model_dir.parent / "albedo.exr").exists() else np.full((maps_px, maps_px, 3), 0.4, np.float32)
    artefacts.write_exr(maps / "albedo.exr", alb * np.linspace(0.8, 1.0, maps_px)[None, :, None])
    n = np.zeros((maps_px, maps_px, 3), np.float32)
    n[..., 2] = 1
    artefacts.write_exr(maps / "normal.exr", n)
    return views, opt, maps


def _complete(run_cli, ict_model_dir, head_dir, views, opt, out):
    return run_cli("complete-head", views, opt, "--out", out, "--model", ict_model_dir, "--head-model", head_dir)


def test_cli_writes_the_contract(run_cli, ict_model, ict_model_dir, head_dir, fitted, tmp_path):
    views, opt, maps = _inputs(ict_model, ict_model_dir, fitted, tmp_path)
    out = tmp_path / "head"
    r = _complete(run_cli, ict_model_dir, head_dir, views, opt, out)
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(out / "head.json", "hifihead.head/2")
    m = doc["metrics"]
    assert m["face_change_mm"] == 0.0 and m["teeth_outside_lips"] == 0
    assert max(m["eye_penetration_mm"].values()) <= 0.2
    v = artefacts.read_ply(out / "head.ply")["vertices"]
    assert v.shape == (ict_model.n_vertices, 3)
    assert sorted(p.name for p in out.iterdir()) == ["head.json", "head.ply"]     # no maps needed, none written
    depth = 0.5 - doc["parts"]["eyeball_left"]["centre"][2]        # the test camera looks down -z from z = 0.5
    assert abs(doc["iris"]["radius_mm"] - 7 * depth / 600 * 1e3) < 0.1

    tex = tmp_path / "head-textures"
    r = run_cli("head-textures", out, maps, "--out", tex, "--model", ict_model_dir, "--head-model", head_dir)
    assert r.exit_code == 0, r.output
    tdoc = artefacts.read_json(tex / "textures.json", "hifihead.head-textures/1")
    s = tdoc["metrics"]["texture_seam_max_8bit"]
    assert s["skin"] < 15.0 and s["skin"] < 0.5 * s["skin_before"]   # 7.1 at these 64 px maps; 1.3 on the demo
    assert {m["name"] for m in tdoc["materials"]} >= {"skin", "head", "eyes", "teeth", "eyelashes"}
    for mat in tdoc["materials"]:
        img = artefacts.read_image(tex / mat["albedo"])
        assert img.shape[2] == (3 if mat["alpha"] == "OPAQUE" else 4)
        assert (tex / mat["normal"]).is_file()
    assert artefacts.read_image(tex / "textures" / "tile0_albedo.png").shape[:2] == (64, 64)
    lash = artefacts.read_image(tex / "textures" / "tile6_albedo.png")[..., 3]
    assert 0 < (lash > 128).mean() < 0.5                         # strands, not a solid card


def test_the_eyes_take_the_heads_iris_colour(run_cli, ict_model, ict_model_dir, head_dir, fitted, tmp_path):
    """head-textures paints the eyes with head.json's iris: a blue iris there gives blue eyes."""
    views, opt, maps = _inputs(ict_model, ict_model_dir, fitted, tmp_path)
    out = tmp_path / "head"
    assert _complete(run_cli, ict_model_dir, head_dir, views, opt, out).exit_code == 0
    eyes = {}
    for colour in ((0.05, 0.04, 0.03), (0.05, 0.12, 0.35)):
        doc = artefacts.read_json(out / "head.json")
        doc["iris"]["colour_linear"] = list(colour)
        artefacts.write_json(out / "head.json", doc)
        tex = tmp_path / f"tex{colour[2]}"
        assert run_cli("head-textures", out, maps, "--out", tex, "--model", ict_model_dir,
                       "--head-model", head_dir).exit_code == 0
        eyes[colour[2]] = artefacts.read_image(tex / "textures" / "eyes_albedo.png")[..., :3].astype(float)
    changed = np.abs(eyes[0.35] - eyes[0.03]).sum(-1) > 10
    assert 0.001 < changed.mean() < 0.5                          # the iris, not the whole eyeball
    assert (eyes[0.35][changed, 2] - eyes[0.03][changed, 2]).mean() > 20


@pytest.mark.parametrize("problem", ["missing", "topology"])
def test_bad_input_one_error_line(run_cli, ict_model, ict_model_dir, head_dir, fitted, tmp_path, problem):
    views, opt, maps = _inputs(ict_model, ict_model_dir, fitted, tmp_path)
    if problem == "missing":
        opt = tmp_path / "nothing"
    else:
        artefacts.write_ply(opt / "mesh.ply", fitted[1][:1000], None)
    out = tmp_path / "head"
    r = _complete(run_cli, ict_model_dir, head_dir, views, opt, out)
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:")
    assert not out.exists()


@pytest.mark.parametrize("problem", ["no_head", "old_head", "no_iris", "map_size", "no_maps"])
def test_head_textures_bad_input_one_error_line(run_cli, ict_model, ict_model_dir, head_dir, fitted, tmp_path, problem):
    views, opt, maps = _inputs(ict_model, ict_model_dir, fitted, tmp_path)
    head = tmp_path / "head"
    assert _complete(run_cli, ict_model_dir, head_dir, views, opt, head).exit_code == 0
    doc = artefacts.read_json(head / "head.json")
    if problem == "no_head":
        head = tmp_path / "nothing"
    elif problem == "old_head":
        artefacts.write_json(head / "head.json", {**doc, "format": "hifihead.head/1"})
    elif problem == "no_iris":
        artefacts.write_json(head / "head.json", {**doc, "iris": {"radius_mm": 6.0}})
    elif problem == "map_size":
        artefacts.write_exr(maps / "normal.exr", np.zeros((32, 32, 3), np.float32))
    else:
        (maps / "albedo.exr").unlink()
    out = tmp_path / "head-textures"
    r = run_cli("head-textures", head, maps, "--out", out, "--model", ict_model_dir, "--head-model", head_dir)
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.output
    assert not out.exists()


def test_views_without_iris_points_get_a_default_iris(run_cli, ict_model, ict_model_dir, head_dir, fitted, tmp_path):
    views, opt, maps = _inputs(ict_model, ict_model_dir, fitted, tmp_path)
    doc = artefacts.read_json(views / "views.json")
    doc["views"][0]["landmarks"]["points2d"] = doc["views"][0]["landmarks"]["points2d"][:68]
    artefacts.write_json(views / "views.json", doc)
    out = tmp_path / "head"
    r = _complete(run_cli, ict_model_dir, head_dir, views, opt, out)
    assert r.exit_code == 0, r.output
    head = artefacts.read_json(out / "head.json", "hifihead.head/2")
    assert head["notes"] and head["iris"]["radius_mm"] == 6.0


def test_the_seam_extension_solves_the_screened_laplace_equation():
    """``textures.screened_extension`` (numpy conjugate gradients) against scipy's direct sparse
    solve of the same system, on a grid mesh whose left column is fixed."""
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    from hifihead.head.textures import screened_extension

    n_side = 30
    idx = np.arange(n_side * n_side).reshape(n_side, n_side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    n = n_side * n_side + 5                                  # five vertices of no triangle
    fixed = np.zeros(n, bool)
    fixed[idx[:, 0]] = True
    rng = np.random.default_rng(3)
    values = np.zeros((n, 3))
    values[fixed] = rng.normal(0, 1, (fixed.sum(), 3))
    values[-5:] = 7.0
    got = screened_extension(tris, fixed, values, 0.05)

    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(float)
    lap = (sparse.diags(np.asarray(adj.sum(1)).ravel()) - adj + 0.05 * sparse.eye(n)).tocsr()
    free = np.setdiff1d(np.unique(tris), np.flatnonzero(fixed))
    want = values.copy()
    want[free] = spsolve(lap[free][:, free].tocsc(), -(lap[free][:, np.flatnonzero(fixed)] @ values[fixed]))
    assert np.abs(got - want).max() < 1e-9 and np.array_equal(got[-5:], values[-5:])
    assert np.array_equal(got[fixed], values[fixed]) and np.abs(got[idx[:, 1]]).max() > 0.01   # it spreads
