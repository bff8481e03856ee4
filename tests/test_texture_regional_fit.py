"""regional-fit: de-lit unwrap of rendered views of a population head, fit, 2K maps, errors."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from hifihead import artefacts, schemas
from hifihead.color import srgb_encode
from hifihead.render import deferred as D
from hifihead.texture import bases as tb
from hifihead.texture import delight, pipeline, regions

from test_texture_bases import HI, LO, package, population  # noqa: F401  (module fixtures)

SIZE, F = 256, 560.0
YAW = {"front": 0.0, "left": 30.0, "right": -30.0}


def _pose(yaw_deg: float) -> np.ndarray:
    y = np.radians(yaw_deg)
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Ry
    T[:3, 3] = (0.0, 0.02, 0.45)
    return T


def _sh() -> torch.Tensor:
    sh = D.ambient_sh(1, level=0.9, dtype=torch.float64)
    sh[0, 1] = -0.3                           # light from above (camera -y)
    sh[0, 2] = -0.25                          # and from the camera
    sh[0, 3, 0] = 0.1                         # a reddish side light
    return sh


@pytest.fixture(scope="module")
def scene(population, ict_model, tmp_path_factory):
    """views/ (3 rendered views) and optimize/ (true shape, poses, SH) of a held-out head."""
    root = tmp_path_factory.mktemp("rfscene")
    subject = population / "held" / "subjects" / "0000"
    V = artefacts.read_ply(subject / "mesh.ply")["vertices"].astype(np.float64)
    albedo = artefacts.read_exr(subject / "albedo.exr")[..., :3]
    tris_idx = ict_model.face_triangles()
    tris = np.asarray(ict_model.triangles)[tris_idx].astype(np.int64)
    tri_uv = np.asarray(ict_model.uv, np.float64)[np.asarray(ict_model.triangle_uv)[tris_idx]]
    K_json = {"width": SIZE, "height": SIZE, "fx": F, "fy": F, "cx": SIZE / 2 - 0.5, "cy": SIZE / 2 - 0.5}
    intr = torch.tensor([[F, F, SIZE / 2 - 0.5, SIZE / 2 - 0.5]], dtype=torch.float64)
    sh = _sh()
    lm68 = np.asarray(ict_model.vertex_sets["landmarks68"])
    views, used = [], []
    for i, (g, yaw) in enumerate(YAW.items()):
        T = _pose(yaw)
        Vc = V @ T[:3, :3].T + T[:3, 3]
        r = D.render(torch.tensor(Vc[None]), torch.tensor(tris), intr, SIZE, SIZE,
                     texture=torch.tensor(albedo.transpose(2, 0, 1)).double(), triangle_uv=torch.tensor(tri_uv), sh=sh)
        img = np.where(r.mask[0].numpy()[..., None], r.rgb[0].numpy(), 0.05)
        (root / "views" / g).mkdir(parents=True)
        artefacts.write_image(root / "views" / g / "color.png", np.round(srgb_encode(np.clip(img, 0, 1)) * 255).astype(np.uint8))
        p = Vc[lm68]
        lm = {"points2d": (p[:, :2] / p[:, 2:] * F + SIZE / 2 - 0.5).tolist(), "points3d": p.tolist()}
        views.append({"group": g, "frame": i, "color": f"{g}/color.png", "depth": f"{g}/depth.exr",
                      "color_intrinsics": K_json, "depth_intrinsics": K_json,
                      "landmarks": {"scheme": "multipie68", **lm}, "multipie68": lm,
                      "rough_pose": {"yaw_deg": yaw, "pitch_deg": 0.0, "roll_deg": 0.0,
                                     "model_to_camera": T.reshape(-1).tolist(), "residual_px": 0.0},
                      "front_to_view": np.eye(4).reshape(-1).tolist(), "relative_pose_method": "identity",
                      "blur_score": 1.0, "rigidity": None})
        used.append({"group": g, "frame": i, "model_to_camera": T.reshape(-1).tolist(),
                     "sh": sh[0].numpy().T.reshape(-1).tolist(), "expressions": {}})
    artefacts.write_json(root / "views" / "views.json", {
        "capture": "synthetic", "model": "ict", "mode": "stills", "rotation_to_upright_applied": 0,
        "groups_found": list(YAW), "groups_missing": [], "landmark_scheme": "multipie68", "views": views},
        "hifihead.views/1")
    (root / "optimize").mkdir()
    artefacts.write_ply(root / "optimize" / "mesh.ply", V, ict_model.triangles)
    # optimize's global albedo: right colours, no detail (the truth blurred)
    artefacts.write_exr(root / "optimize" / "albedo.exr", cv2.GaussianBlur(albedo, (0, 0), HI / 16))
    artefacts.write_json(root / "optimize" / "optimize.json", {
        "views": "views", "fit_init": "init", "model": "ict", "settings": {"iterations": 0, "weights": {}},
        "reference": {"group": "front", "frame": 0, "camera": "upright"},
        "shape": {"n_components": 0, "identity": []}, "albedo": None, "views_used": used,
        "final_losses": {}, "identity_cosine": {"init": None, "final": None}, "timings": {},
        "files": {"mesh": "mesh.ply", "mesh_front": "mesh_front.ply", "albedo": "albedo.exr", "renders": {}, "overlays": {}, "losses": "losses.json"}},
        "hifihead.optimize/1")
    return root, albedo


def test_regional_fit_cli(scene, package, ict_model_dir, tmp_path, run_cli):  # noqa: F811
    root, albedo = scene
    out = tmp_path / "rf"
    res = run_cli("regional-fit", root / "views", root / "optimize", "--out", out, "--bases", package,
                  "--model", ict_model_dir)
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "regional-fit.json").read_text())
    schemas.validate_format(doc, pipeline.FORMAT, "regional-fit.json")
    assert doc["resolution"] == {"lo": LO, "hi": HI} and doc["coverage"] > 0.6
    assert sum(r["n_coefficients"] for r in doc["regions"].values()) == 40
    alb = artefacts.read_exr(out / "albedo_2048.exr")
    nrm = artefacts.read_exr(out / "normal_2048.exr")
    assert alb.shape == nrm.shape == (HI, HI, 3)
    assert np.allclose(np.linalg.norm(nrm, axis=-1), 1, atol=2e-3)
    for name in ("albedo_2048.png", "normal_2048.png", "delit_512.png", "delit_512.exr", "coefficients.npz"):
        assert (out / name).stat().st_size > 0
    # the fitted albedo is close to the truth where the views saw the face, and beats the mean
    B = tb.load(package)
    seen = cv2.resize(cv2.imread(str(out / "weight_512.png"), cv2.IMREAD_GRAYSCALE), (HI, HI),
                      interpolation=cv2.INTER_NEAREST) > 0
    seen &= B.labels_hi != regions.OUTSIDE
    err = np.abs(alb - albedo)[seen].mean()
    mean_maps, _ = __import__("hifihead.texture.regional", fromlist=["x"]).synthesize(
        B, {k: np.zeros(len(np.load(out / "coefficients.npz")[k])) for k in B.regions})
    assert err < 0.03 and err < 0.6 * np.abs(mean_maps - albedo)[seen].mean()


def test_delighting_divides_out_the_shading(scene, ict_model):
    root, albedo = scene
    views = artefacts.read_json(root / "views" / "views.json")
    opt = artefacts.read_json(root / "optimize" / "optimize.json")
    V = artefacts.read_ply(root / "optimize" / "mesh.ply")["vertices"].astype(np.float64)
    truth = cv2.resize(albedo, (LO, LO), interpolation=cv2.INTER_AREA)
    lit = delight.delit_unwrap(root / "views", views, opt, ict_model, V, LO)
    flat = json.loads(json.dumps(opt))
    for u in flat["views_used"]:
        u["sh"] = [1.0] + [0.0] * 8 + [1.0] + [0.0] * 8 + [1.0] + [0.0] * 8       # ambient: no de-lighting
    raw = delight.delit_unwrap(root / "views", views, flat, ict_model, V, LO)
    m = (lit.weight > 0) & (raw.weight > 0)
    assert m.sum() > 0.4 * LO * LO * 0.6
    e_lit = np.median(np.abs(lit.albedo - truth)[m])
    e_raw = np.median(np.abs(raw.albedo - truth)[m])
    assert e_lit < 0.015 and e_lit < 0.5 * e_raw
    # grazing texels are dropped
    assert all(v["dropped_grazing"] > 0 for v in lit.views)


def test_several_resolutions_in_one_pass_give_each_resolutions_own_map(scene, ict_model):
    """regional-fit unwraps the bases' resolution and the detail's in one pass (the views'
    images, z-buffers and hulls made once): the maps are those of one call per resolution."""
    root, _ = scene
    views = artefacts.read_json(root / "views" / "views.json")
    opt = artefacts.read_json(root / "optimize" / "optimize.json")
    V = artefacts.read_ply(root / "optimize" / "mesh.ply")["vertices"].astype(np.float64)
    ref = pipeline.global_albedo(root / "optimize", opt, 2 * LO)
    joint = delight.delit_unwraps(root / "views", views, opt, ict_model, V, [LO, 2 * LO], references=[None, ref])
    alone = [delight.delit_unwrap(root / "views", views, opt, ict_model, V, LO),
             delight.delit_unwrap(root / "views", views, opt, ict_model, V, 2 * LO, reference=ref)]
    for a, b in zip(joint, alone):
        assert a.albedo.shape == b.albedo.shape and a.covered.any()
        assert np.array_equal(a.albedo, b.albedo) and np.array_equal(a.weight, b.weight)
        assert a.views == b.views


def test_low_band_from_the_global_albedo_removes_a_wrong_lighting(scene, ict_model):
    """One view's SH 25 % too bright and tinted (optimize's lighting can be far off on a
    view): its de-lit map is too dark there; taking each view's low band from the global
    albedo (here the truth blurred) removes the error and keeps the detail."""
    root, albedo = scene
    views = artefacts.read_json(root / "views" / "views.json")
    opt = artefacts.read_json(root / "optimize" / "optimize.json")
    V = artefacts.read_ply(root / "optimize" / "mesh.ply")["vertices"].astype(np.float64)
    wrong = json.loads(json.dumps(opt))
    sh = np.asarray(wrong["views_used"][1]["sh"]).reshape(3, 9)
    wrong["views_used"][1]["sh"] = (sh * np.array([[1.35], [1.25], [1.1]])).reshape(-1).tolist()
    truth = cv2.resize(albedo, (LO, LO), interpolation=cv2.INTER_AREA)
    ref = pipeline.global_albedo(root / "optimize", opt, LO)
    plain = delight.delit_unwrap(root / "views", views, wrong, ict_model, V, LO)
    fixed = delight.delit_unwrap(root / "views", views, wrong, ict_model, V, LO, reference=ref, low_sigma=0.04)
    m = (plain.weight > 0) & (fixed.weight > 0)
    e_plain, e_fixed = (float(np.abs(t.albedo - truth)[m].mean()) for t in (plain, fixed))
    assert e_fixed < 0.5 * e_plain and e_fixed < 0.02, (e_plain, e_fixed)
    # the detail (truth minus its blur) is still there: the result is closer to the truth than the reference
    e_ref = float(np.abs(ref - truth)[m].mean())
    assert e_fixed < 0.8 * e_ref


def test_low_band_match_keeps_detail_and_holes():
    rng = np.random.default_rng(0)
    n = 96
    yy, xx = np.mgrid[0:n, 0:n] / n
    smooth = np.dstack([0.5 + 0.1 * xx, 0.4 + 0.1 * yy, 0.3 + 0.05 * xx * yy]).astype(np.float32)
    detail = (1 + 0.2 * (rng.random((n, n, 1)) - 0.5)).astype(np.float32)
    truth = smooth * detail
    shading = np.dstack([0.7 + 0.5 * xx, 1.2 - 0.4 * yy, 0.9 + 0.2 * xx]).astype(np.float32)
    valid = np.ones((n, n), bool)
    valid[30:50, 30:60] = False                           # a hole (an eye): neither counts
    img = np.where(valid[..., None], truth * shading, 0.0)
    out = delight.low_band_match(img, valid, smooth, sigma=6.0)
    assert (out[~valid] == 0).all()
    e_in, e_out = np.abs(img - truth)[valid].mean(), np.abs(out - truth)[valid].mean()
    assert e_out < 0.1 * e_in and e_out < 0.006, (e_in, e_out)


def test_blend_global_mixes_the_named_region_only():
    from types import SimpleNamespace

    from hifihead.texture import regional

    n = 64
    labels = np.full((n, n), 1, np.uint8)
    labels[20:44, 16:48] = 0                              # region "lips" in the middle
    bases = SimpleNamespace(labels_hi=labels, regions=["lips", "cheeks"], hi=n)
    a = np.full((n, n, 3), 0.2, np.float32)
    g = np.full((n, n, 3), 0.6, np.float32)
    hard = regional.blend_global(bases, a, g, {"lips": 0.75})
    assert np.allclose(hard[labels == 0], 0.25 * 0.2 + 0.75 * 0.6) and np.array_equal(hard[labels == 1], a[labels == 1])
    out = regional.blend_global(bases, a, g, {"lips": 0.75}, sigma=1 / n)
    assert np.allclose(out[32, 32], 0.25 * 0.2 + 0.75 * 0.6, atol=1e-4)   # inside: the share
    assert np.allclose(out[2, 2], 0.2) and np.allclose(out[60, 60], 0.2)   # far outside: untouched
    row = out[32, :, 0]
    assert np.all(np.diff(row[:32]) >= -1e-6) and 0.2 < row[16] < 0.5      # feathered: a ramp at the border
    assert np.array_equal(regional.blend_global(bases, a, g, {"lips": 0.0}), a)


def test_bad_input_writes_nothing(scene, package, ict_model_dir, tmp_path, run_cli):  # noqa: F811
    root, _ = scene
    out = tmp_path / "rf"
    res = run_cli("regional-fit", root / "views", tmp_path / "missing", "--out", out, "--bases", package,
                  "--model", ict_model_dir)
    assert res.exit_code == 2 and "optimize.json" in res.output and not out.exists()
    res = run_cli("regional-fit", root / "views", root / "optimize", "--out", out, "--bases", package,
                  "--model", ict_model_dir, "--hi", 2048)
    assert res.exit_code == 2 and "256 px" in res.output and not out.exists()
    other = tmp_path / "other"
    shutil.copytree(package, other)
    doc = json.loads((other / "texture-bases.json").read_text())
    doc["model"]["n_vertices"] = 1234
    (other / "texture-bases.json").write_text(json.dumps(doc))
    res = run_cli("regional-fit", root / "views", root / "optimize", "--out", out, "--bases", other,
                  "--model", ict_model_dir)
    assert res.exit_code == 2 and "1234 vertices" in res.output and not out.exists()
