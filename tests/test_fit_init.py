"""fit-init: albedo PCA model, landmark shape fit, texture unwrap/blend/albedo fit, CLI end to end."""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from conftest import view_landmarks
from hifihead import artefacts
from hifihead.albedo import model as albedo
from hifihead.capture.camera import Intrinsics
from hifihead.color import srgb_encode
from hifihead.fitting import landmarks as L
from hifihead.fitting import shape_init as S
from hifihead.fitting import texture_init as T
from hifihead.render.raycast import raycast


def _pose(yaw_deg: float, pitch_deg: float = 0.0, t=(0.0, 0.0, 0.5)) -> np.ndarray:
    """Model -> OpenCV camera (4, 4): the model's y up / z out of the face to y down / z forward."""
    M = np.eye(4)
    M[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("yx", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    M[:3, 3] = t
    return M


def _apply(T4: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T4[:3, :3].T + T4[:3, 3]


def _table_points(model, V):
    """The low-spread MediaPipe table points on shape V: vertex ids (L, 3), bary (L, 3), points (L, 3)."""
    rows = [p for p in L.mediapipe_table()["points"] if p["spread_mm"] <= 4.0]
    tri = model.triangles[[p["triangle"] for p in rows]]
    bary = np.array([p["bary"] for p in rows])
    return tri, bary, L.points_on(V, tri, bary)


def _synthetic_views(model, V, poses, rng, noise=0.001, contour=True):
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    tri, bary, pts = _table_points(model, V)
    vert = np.concatenate([np.stack([lm68[17:]] * 3, 1), tri])
    b = np.concatenate([np.tile([1.0, 0, 0], (51, 1)), bary])
    p = np.concatenate([V[lm68[17:]], pts])
    chains = L.jaw_polyline(model.vertex_sets)
    views = []
    for i, P in enumerate(poses):
        obs = _apply(P, p) + rng.normal(0, noise, p.shape)
        w = np.r_[L.multipie_weights()[17:], np.full(len(pts), 0.5)]
        corr = L.Correspondences(vert, b, obs, w, np.array(["x"] * len(obs)))
        if contour:
            # contour points anywhere along the jaw segments (not at vertices): they must slide
            ch = chains[i % 2]
            s = rng.integers(0, len(ch) - 1, 17)
            u = rng.uniform(0, 1, 17)[:, None]
            cpts = _apply(P, (1 - u) * V[ch[s]] + u * V[ch[s + 1]])
        else:
            cpts = np.full((17, 3), np.nan)
        views.append(S.ViewLandmarks(f"v{i}", corr, cpts))
    return views


# --- shape ------------------------------------------------------------------------------------

def test_shape_fit_recovers_identity_and_poses(ict_model):
    rng = np.random.default_rng(0)
    V = ict_model.shape(rng.standard_normal(100))
    poses = [_pose(0), _pose(30), _pose(-30), _pose(0, 20)]
    views = _synthetic_views(ict_model, V, poses, rng)
    fit = S.fit_shape(ict_model.mean, ict_model.identity, ict_model.vertex_sets, views)
    V2 = ict_model.shape(fit.coeffs)
    lm = np.asarray(ict_model.vertex_sets["landmarks68"])
    err_fit = np.linalg.norm(V2[lm] - V[lm], axis=1).mean()
    err_mean = np.linalg.norm(ict_model.mean[lm] - V[lm], axis=1).mean()
    assert err_fit < 0.002 and err_fit < 0.6 * err_mean
    assert np.all(np.array(fit.rms_mm) < 2.5)                      # noise: 1 mm per axis
    assert all(m >= 12 for m in fit.contour_matched)                # sliding contour found the jaw
    for P, Q in zip(poses, fit.poses):
        # the placed shapes agree in each camera (poses and shape share a gauge)
        assert np.linalg.norm(_apply(P, V[lm]) - _apply(Q, V2[lm]), axis=1).mean() < 0.0015
        dR = P[:3, :3].T @ Q[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 4.0
        assert np.linalg.norm(P[:3, 3] - Q[:3, 3]) < 0.01
    assert fit.history[-1] <= fit.history[0]


def test_ridge_keeps_coefficients_bounded_with_few_landmarks(ict_model):
    rng = np.random.default_rng(1)
    V = ict_model.shape(rng.standard_normal(100))
    lm = np.asarray(ict_model.vertex_sets["landmarks68"])[[36, 39, 42, 45, 30, 48, 54, 8]]
    P = _pose(10)
    obs = _apply(P, V[lm]) + rng.normal(0, 0.002, (len(lm), 3))
    corr = L.Correspondences(np.stack([lm] * 3, 1), np.tile([1.0, 0, 0], (len(lm), 1)), obs,
                             np.ones(len(lm)), np.array(["x"] * len(lm)))
    view = [S.ViewLandmarks("front", corr, np.full((17, 3), np.nan))]
    ridge = S.fit_shape(ict_model.mean, ict_model.identity, ict_model.vertex_sets, view, poses=[P])
    loose = S.fit_shape(ict_model.mean, ict_model.identity, ict_model.vertex_sets, view, poses=[P], reg=1e-9)
    # 24 numbers cannot pin 100 modes: the prior keeps the solution near the mean
    assert np.linalg.norm(ridge.coeffs) < 5.0
    assert np.linalg.norm(loose.coeffs) > 3 * np.linalg.norm(ridge.coeffs)
    assert np.all(np.isfinite(ridge.coeffs))


def test_nearest_on_polylines_is_on_segment():
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    ids, bary, d = L.nearest_on_polylines(np.array([[0.3, 0.2, 0.0], [1.5, 0.5, 0.0]]), verts, [np.array([0, 1, 2])])
    q = L.points_on(verts, ids, bary)
    np.testing.assert_allclose(q, [[0.3, 0, 0], [1, 0.5, 0]], atol=1e-12)
    np.testing.assert_allclose(d, [0.2, 0.5])


def test_view_correspondences_use_table_and_skip_missing(ict_model):
    lm68 = np.asarray(ict_model.vertex_sets["landmarks68"])
    pts3 = [[0.0, 0.0, 0.5]] * 478
    pts3[1] = None
    mp68 = [[0.0, 0.0, 0.5]] * 68
    mp68[30] = None
    view = {"landmarks": {"scheme": "mediapipe478", "points3d": pts3}, "multipie68": {"points3d": mp68}}
    corr, contour = L.view_correspondences(view, lm68, ict_model.triangles)
    assert contour.shape == (17, 3)
    assert (corr.kind == "mp68").sum() == 50                         # 51 inner points, one missing
    assert (corr.kind == "mediapipe").sum() > 50
    assert np.isfinite(corr.observed).all() and (corr.weight > 0).all()


# --- texture ----------------------------------------------------------------------------------

def _smooth_maps(rng, n, r=64):
    import cv2
    return np.stack([cv2.GaussianBlur(rng.uniform(0, 1, (r, r, 3)).astype(np.float32), (0, 0), 4) * 0.5 + 0.2
                     for _ in range(n)])


def test_albedo_pca_reconstructs_a_map_in_the_span(tmp_path):
    rng = np.random.default_rng(2)
    maps = _smooth_maps(rng, 5)
    paths = []
    for i, m in enumerate(maps):
        paths.append(tmp_path / f"{i}.exr")
        artefacts.write_exr(paths[-1], np.kron(m, np.ones((2, 2, 1))))     # stored at 128, model at 64
    mean, basis, var = albedo.build(paths, resolution=64)
    assert basis.shape == (4, 64, 64, 3) and np.all(np.diff(var) <= 1e-12)
    # basis at one std: the training coefficients have unit variance
    X = (maps - mean).reshape(5, -1)
    B = basis.reshape(4, -1)
    c = np.linalg.lstsq(B.T, X.T, rcond=None)[0]
    np.testing.assert_allclose(np.var(c, axis=1, ddof=1), 1.0, rtol=1e-3)
    pkg = albedo.load(albedo.save(tmp_path / "alb", mean, basis, var, {"dataset": "x", "n_maps": 5}).parent)
    assert pkg.n_components == 4 and pkg.basis.dtype == np.float16
    # a map in the span, seen on 60% of the texels: ridge regression finds its coefficients
    c_gt = np.array([1.0, -0.5, 0.3, 0.8])
    target = pkg.albedo(c_gt)
    want = pkg.mean.astype(np.float32)                  # the map is the float32 sum, mode by mode
    for k, ck in enumerate(c_gt.astype(np.float32)):
        want = want + ck * pkg.basis[k].astype(np.float32)
    assert target.dtype == np.float32 and np.array_equal(target, want)
    valid = rng.uniform(size=(64, 64)) < 0.6
    c_fit = T.fit_albedo(target, valid, pkg.mean, pkg.basis, reg=1e-6)
    np.testing.assert_allclose(c_fit, c_gt, atol=0.01)
    np.testing.assert_allclose(pkg.albedo(c_fit), target, atol=2e-3)
    # a strong prior shrinks towards the mean
    assert np.linalg.norm(T.fit_albedo(target, valid, pkg.mean, pkg.basis, reg=1e9)) < 1e-3


def test_pyramid_blend_keeps_inputs_away_from_the_seam():
    a = np.full((64, 64, 3), 0.2, np.float32)
    b = np.full((64, 64, 3), 0.8, np.float32)
    m = np.zeros((2, 64, 64), np.float32)
    m[0, :, :32] = 1
    m[1, :, 32:] = 1
    out, covered = T.pyramid_blend([a, b], m, levels=4)
    assert covered.all()
    np.testing.assert_allclose(out[:, :8], 0.2, atol=1e-4)
    np.testing.assert_allclose(out[:, -8:], 0.8, atol=1e-4)
    assert 0.2 < out[0, 32, 0] < 0.8
    same, _ = T.pyramid_blend([a, a], m, levels=4)
    np.testing.assert_allclose(same, 0.2, atol=1e-5)
    # a view's unmasked texels never leak in (they are replaced by its masked neighbours)
    c = a.copy()
    c[:, 32:] = 5.0
    out2, _ = T.pyramid_blend([c, b], m, levels=4)
    assert out2.max() <= 0.8 + 1e-4


def test_view_masks_prefer_front_inside_hull():
    w_front = np.full((8, 8), 0.6, np.float32)
    w_side = np.full((8, 8), 0.8, np.float32)
    hull = np.zeros((8, 8), bool)
    hull[:, :4] = True
    masks = T.view_masks([w_front, w_side], [hull, np.ones((8, 8), bool)], front=0, smooth=0)
    assert masks[0][:, :4].all() and not masks[0][:, 4:].any() and masks[1][:, 4:].all()
    assert (masks.sum(0) == 1).all()


# --- end to end -------------------------------------------------------------------------------

def _write_views(model, V, out, rng):
    """A select-frames-like folder: front and left views rendered from shape V by ray casting
    (colour: a smooth function of model position), landmarks from the correspondence table."""
    K = Intrinsics(240, 320, 330.0, 330.0, 119.5, 159.5)
    table = L.mediapipe_table()
    tri = model.triangles[[p["triangle"] for p in table["points"]]]
    bary = np.array([p["bary"] for p in table["points"]])
    mp = L.points_on(V, tri, bary)
    colour_v = np.clip(0.35 + 2.0 * (V - V.mean(0)) * [1.0, 0.5, 0.8], 0.05, 0.95)
    views = []
    front_T = None
    for group, yaw in (("front", 0.0), ("left", 28.0)):
        P = _pose(yaw, 0.0, (0.0, 0.01, 0.42))
        front_T = P if front_T is None else front_T
        Vc = _apply(P, V)
        frag = raycast(Vc, model.triangles, K)
        pix, tid, b = frag.hits()
        img = np.zeros((K.height * K.width, 3), np.float32)
        img[pix] = np.einsum("mk,mkc->mc", b, colour_v[model.triangles[tid]])
        (out / group).mkdir(parents=True)
        artefacts.write_image(out / group / "color.png",
                              np.round(srgb_encode(img.reshape(K.height, K.width, 3)) * 255).astype(np.uint8))
        artefacts.write_exr(out / group / "depth.exr", frag.depth)
        p3 = _apply(P, mp) + rng.normal(0, 0.0005, mp.shape)
        F = np.linalg.inv(front_T) if group == "front" else P @ np.linalg.inv(front_T)
        views.append({
            "group": group, "frame": len(views), "color": f"{group}/color.png", "depth": f"{group}/depth.exr",
            "color_intrinsics": K.to_json(), "depth_intrinsics": K.to_json(),
            **view_landmarks(p3, frag.depth, K),
            "rough_pose": {"yaw_deg": yaw, "pitch_deg": 0.0, "roll_deg": 0.0, "model_to_camera": P.reshape(-1),
                           "residual_px": 1.0},
            "front_to_view": (np.eye(4) if group == "front" else F).reshape(-1),
            "relative_pose_method": "identity", "blur_score": 100.0, "rigidity": None})
    artefacts.write_json(out / "views.json", {
        "capture": "capture", "model": "models/ict", "mode": "stills", "rotation_to_upright_applied": 0,
        "groups_found": ["front", "left"], "groups_missing": [], "landmark_scheme": "mediapipe478",
        "views": views}, "hifihead.views/1")
    return colour_v


def test_fit_init_cli_end_to_end(ict_model, ict_model_dir, tmp_path, run_cli):
    rng = np.random.default_rng(3)
    c_gt = rng.standard_normal(100) * 0.8
    V = ict_model.shape(c_gt)
    views_dir = tmp_path / "views"
    colour_v = _write_views(ict_model, V, views_dir, rng)
    # a tiny albedo model at 64 px
    maps = _smooth_maps(rng, 3, 64)
    paths = []
    for i, m in enumerate(maps):
        paths.append(tmp_path / f"a{i}.exr")
        artefacts.write_exr(paths[-1], m)
    alb_dir = tmp_path / "albedo"
    albedo.save(alb_dir, *albedo.build(paths, 64), {"dataset": "maps", "n_maps": 3})

    out = tmp_path / "fit"
    res = run_cli("fit-init", views_dir, "--out", out, "--model", ict_model_dir, "--albedo", alb_dir)
    assert res.exit_code == 0, res.output
    doc = artefacts.read_json(out / "fit-init.json", "hifihead.fit-init/1")
    for f in ("mesh.ply", "mesh_front.ply", "texture.exr", "texture.png", "masks/front.png", "masks/left.png",
              "albedo_init.exr", "coverage.png"):
        assert (out / f).is_file(), f
    assert [p["group"] for p in doc["poses"]] == ["front", "left"]
    assert doc["albedo"]["n_components"] == 2 and doc["texture"]["resolution"] == 64
    assert doc["texture"]["coverage"] > 0.5
    assert all(p["rms_mm"] < 3.0 for p in doc["poses"])
    # the fitted mesh in the front camera is close to the truth there
    mesh = artefacts.read_ply(out / "mesh_front.ply")["vertices"]
    lm = np.asarray(ict_model.vertex_sets["landmarks68"])[17:]
    P = _pose(0.0, 0.0, (0.0, 0.01, 0.42))
    assert np.linalg.norm(mesh[lm] - _apply(P, V[lm]), axis=1).mean() < 0.003
    # the blended texture matches the rendered colours where seen (same smooth colour field)
    tex = artefacts.read_exr(out / "texture.exr")
    assert tex.shape == (64, 64, 3) and np.isfinite(tex).all()
    masks = [artefacts.read_image(out / "masks" / f"{g}.png") > 0 for g in ("front", "left")]
    assert masks[0].sum() > masks[1].sum() > 0 and not (masks[0] & masks[1]).any()
    from hifihead.synth.face_uv import face_triangles
    layout = T.texel_layout(ict_model.uv, ict_model.triangle_uv, face_triangles(ict_model), 64)
    expected = T.bake(layout, colour_v, ict_model.triangles)
    seen = (masks[0] | masks[1]) & layout.mask
    assert seen.sum() > 500
    assert np.median(np.abs(tex[seen] - expected[seen])) < 0.01
    assert json.loads((out / "mesh_front.json").read_text())["camera"] == "upright"


def test_fit_init_in_two_processes_writes_the_same_files_and_reports_a_worker_s_bad_input(
        ict_model, ict_model_dir, tmp_path, run_cli):
    rng = np.random.default_rng(4)
    views_dir = tmp_path / "views"
    _write_views(ict_model, ict_model.shape(rng.standard_normal(100) * 0.5), views_dir, rng)
    outs = {}
    for workers in (1, 2):          # two views: the second ("left") is unwrapped in the worker
        outs[workers] = tmp_path / f"fit{workers}"
        res = run_cli("fit-init", views_dir, "--out", outs[workers], "--model", ict_model_dir,
                      "--resolution", "64", "--workers", str(workers))
        assert res.exit_code == 0, res.output
    files = sorted(p.relative_to(outs[1]) for p in outs[1].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(outs[2]) for p in outs[2].rglob("*") if p.is_file())
    for f in files:
        if f.name != "fit-init.json":
            assert (outs[1] / f).read_bytes() == (outs[2] / f).read_bytes(), f
    docs = [json.loads((outs[w] / "fit-init.json").read_text()) for w in (1, 2)]
    for d in docs:
        d.pop("timings")
    assert docs[0] == docs[1]
    # a view the worker reads is broken: the one error line names it, nothing is written
    (views_dir / "left" / "color.png").write_bytes(b"not a png")
    res = run_cli("fit-init", views_dir, "--out", tmp_path / "bad", "--model", ict_model_dir,
                  "--resolution", "64", "--workers", "2")
    assert res.exit_code == 2 and "left/color.png" in res.output + (res.stderr or "")
    assert not (tmp_path / "bad").exists()


def test_fit_init_missing_views_is_an_input_error(ict_model_dir, tmp_path, run_cli):
    res = run_cli("fit-init", tmp_path / "nope", "--out", tmp_path / "o", "--model", ict_model_dir)
    assert res.exit_code == 2 and "views.json" in res.output + (res.stderr or "")
    assert not (tmp_path / "o").exists()


def test_build_albedo_cli_on_population(ict_model_dir, tmp_path, run_cli):
    from hifihead.synth import population

    population.generate(ict_model_dir, tmp_path / "pop", n=3, seed=1, resolution=64)
    res = run_cli("model", "build-albedo", tmp_path / "pop", "--out", tmp_path / "alb", "--resolution", "32")
    assert res.exit_code == 0, res.output
    pkg = albedo.load(tmp_path / "alb")
    assert pkg.n_components == 2 and pkg.mean.shape == (32, 32, 3)
    assert 0.0 < float(pkg.mean.mean()) < 1.0
    assert json.loads((tmp_path / "alb" / "albedo.json").read_text())["source"]["n_maps"] == 3
    # a too-small dataset is an input error, not a traceback
    bad = run_cli("model", "build-albedo", tmp_path / "nope", "--out", tmp_path / "alb2")
    assert bad.exit_code == 2
