"""Hair: the style library, the simulator's independent hair, estimation and the stage."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from hifihead import artefacts
from hifihead.capture.camera import Intrinsics
from hifihead.cli import cli
from hifihead.errors import InputError
from hifihead.hair import colour, library, shells, styles
from hifihead.model import package
from hifihead.synth import scalp_hair, scene, simulator, trajectory

K_SMALL = Intrinsics(240, 320, 296.36, 296.87, 119.87, 159.73)


_ICT_DIR: list[str] = []


def ict_dir() -> str:
    """The session's imported ICT package (the `model` fixture sets it)."""
    return _ICT_DIR[0]


@pytest.fixture(scope="module")
def model(ict_model_dir):
    _ICT_DIR[:] = [str(ict_model_dir)]
    return package.load(ict_model_dir)


@pytest.fixture(scope="module")
def head(model):
    """An identity far from the mean: the hair must follow its scalp."""
    rng = np.random.default_rng(3)
    v = model.shape(rng.normal(0, 1.5, model.identity.shape[0]))
    tris, parts, skin_t, lm = library.model_head(model)
    return v, tris, parts, skin_t, lm


def test_style_table():
    names = [s.name for s in styles.STYLES]
    assert len(names) >= 12 and len(set(names)) == len(names)
    assert {s.length_class for s in styles.STYLES} == set(styles.LENGTH_CLASSES)
    # the simulator labels with the same names and length classes
    assert set(names) == set(scalp_hair.STYLES)
    assert all(scalp_hair.LENGTH_CLASS[s.name] == s.length_class for s in styles.STYLES)


@pytest.mark.parametrize("name", ["short", "long_wavy", "ponytail", "afro", "bun", "fringe"])
def test_shells_stay_outside_the_scalp(head, name):
    v, _, _, skin_t, lm = head
    mesh = shells.generate(v, skin_t, v[lm], styles.BY_NAME[name], resolution=64)
    assert 1000 < len(mesh.triangles) <= 30000
    assert shells.inside_count(mesh.vertices, shells.Skin(v, skin_t)) == 0
    assert mesh.uv.min() >= 0 and mesh.uv.max() <= 1
    assert mesh.coverage.shape == (64, 64) and mesh.coverage.max() > 0.9
    # hair sits on the skull: above the chin (long hair hangs below), around the head centre
    frame = shells.head_frame(v, skin_t, v[lm])
    assert np.median(np.linalg.norm(mesh.vertices - frame.centre, axis=1)) < 0.2


def test_bald_style_is_empty(head):
    v, _, _, skin_t, lm = head
    assert len(shells.generate(v, skin_t, v[lm], styles.BY_NAME["bald"], resolution=64).triangles) == 0


def test_melanin_round_trip():
    for e, p in [(0.3, 0.2), (2.0, 0.5), (8.0, 1.0), (0.5, 2.0)]:
        got = colour.to_melanin(colour.from_melanin(e, p))
        assert got == pytest.approx((e, p), rel=1e-3, abs=1e-3)


def test_melanin_of_colours_no_pigment_mix_makes_is_scipys_nnls():
    """Colours outside the two pigments' cone (one pigment or none at the optimum) get
    scipy's non-negative least squares answer."""
    from scipy.optimize import nnls

    A = np.stack([colour.EUMELANIN, colour.PHEOMELANIN], axis=1)
    rng = np.random.default_rng(3)
    on_axis = 0
    for rgb in rng.random((500, 3)) ** rng.uniform(0.3, 3.0, (500, 1)):
        b = -np.log(np.clip(rgb, 1e-8, None) / colour.UNPIGMENTED)
        want = nnls(A, b)[0]
        on_axis += int((want == 0).any())
        assert colour.to_melanin(rgb) == pytest.approx(tuple(want), abs=1e-9)
    assert on_axis > 50


def test_library_package(model, tmp_path):
    subset = tuple(styles.BY_NAME[n] for n in ("bald", "short", "ponytail"))
    path = library.build(model, ict_dir(), tmp_path / "hair", subset, resolution=64)
    lib = library.load(tmp_path / "hair")
    assert [s.name for s in lib.styles] == ["bald", "short", "ponytail"]
    doc = artefacts.read_json(path, library.FORMAT)
    assert all(s["inside_vertices"] == 0 and s["n_triangles"] <= 30000 for s in doc["styles"])
    assert artefacts.read_image(tmp_path / "hair" / "preview.png").shape[2] == 3
    assert len(lib.mesh("short").triangles) > 1000
    (tmp_path / "hair" / "styles" / "short.npz").unlink()
    with pytest.raises(InputError):
        library.load(tmp_path / "hair")


def _sim_head(model, style: str, seed: int = 0) -> scene.SimHead:
    rng = np.random.default_rng(seed)
    v = model.shape(rng.normal(0, 1, model.identity.shape[0]))
    albedo = np.full((64, 64, 3), (0.55, 0.38, 0.3), np.float32)
    h = scene.head_from_model(model, v, albedo, {"eyeball_left": (0.8, 0.8, 0.8), "eyeball_right": (0.8, 0.8, 0.8)},
                              (0.55, 0.38, 0.3), "population", "test")
    h.hair = scalp_hair.grow_hair(h.vertices, h.triangles, h.landmarks68, style, np.random.default_rng(seed),
                                  eumelanin=3.0, pheomelanin=0.6)
    h.hair_style = style
    return h


def _cfg(n_frames: int = 3) -> simulator.SimConfig:
    base = simulator.SimConfig()
    return dataclasses.replace(base, intrinsics=K_SMALL, protocol=trajectory.Protocol(n_frames=n_frames, blinks=0, mouth_openings=0),
                               color=dataclasses.replace(base.color, blur_fraction=0.0))


def test_sim_hair_changes_only_hair_pixels(model):
    h = _sim_head(model, "short")
    cfg = _cfg()
    with_hair = simulator.render_frame(h, cfg, simulator.plan_capture(h, cfg), 0)
    hair = h.hair
    h.hair = None
    bare = simulator.render_frame(h, cfg, simulator.plan_capture(h, cfg), 0)
    assert "hair_mask" not in bare
    mask = with_hair["hair_mask"]
    assert 500 < mask.sum() < 0.5 * mask.size
    assert (with_hair["color"][~mask] == bare["color"][~mask]).all()
    assert (with_hair["color"][mask] != bare["color"][mask]).any(axis=-1).mean() > 0.8
    h.hair = hair


def _sh_in_optimize_basis(light_sh: np.ndarray) -> np.ndarray:
    """The simulator's SH light (9, 3) expressed in optimize's irradiance basis (9, 3)."""
    import torch

    from hifihead.render.deferred import sh_basis
    n = np.random.default_rng(0).normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    target = simulator.sh_basis(n) @ light_sh
    return np.linalg.lstsq(sh_basis(torch.from_numpy(n)).numpy(), target, rcond=None)[0]


def _write_views(tmp, model, h: scene.SimHead, frames=(0, 1)):
    """A views folder and an optimize.json of simulated frames with their true poses and light
    (what select-frames and optimize would give at best); the rig's head is the true head."""
    cfg = _cfg(n_frames=8)
    plan = simulator.plan_capture(h, cfg)
    sh = _sh_in_optimize_basis(plan.light["sh"])
    views, used, masks = [], [], {}
    K = K_SMALL.to_json()
    K["distortion"] = []
    for k, i in enumerate(frames):
        f = simulator.render_frame(h, cfg, plan, i)
        group = ["front", "left", "right", "up"][k]
        (tmp / "views" / group).mkdir(parents=True)
        artefacts.write_image(tmp / "views" / group / "color.png", f["color"])
        artefacts.write_exr(tmp / "views" / group / "depth.exr", f["depth"].astype(np.float32))
        masks[group] = f.get("hair_mask")
        pts = {"points2d": [[0.0, 0.0]] * 68, "points3d": [[0.0, 0.0, 0.0]] * 68}
        views.append({"group": group, "frame": i, "color": f"{group}/color.png", "depth": f"{group}/depth.exr",
                      "color_intrinsics": K, "depth_intrinsics": K, "landmarks": {"scheme": "multipie68", **pts},
                      "multipie68": pts, "rough_pose": {"yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0,
                                                       "model_to_camera": f["model_to_camera"].reshape(-1).tolist(), "residual_px": 0.0},
                      "front_to_view": np.eye(4).reshape(-1).tolist(), "relative_pose_method": "identity",
                      "blur_score": 10.0, "rigidity": None})
        used.append({"group": group, "frame": i, "model_to_camera": f["model_to_camera"].reshape(-1).tolist(),
                     "sh": sh.T.reshape(-1).tolist()})
    artefacts.write_json(tmp / "views" / "views.json", {
        "capture": "test", "model": "models/ict", "mode": "video", "rotation_to_upright_applied": 0,
        "groups_found": [v["group"] for v in views], "groups_missing": [], "landmark_scheme": "multipie68",
        "views": views}, "hifihead.views/1")
    (tmp / "optimize").mkdir()
    artefacts.write_json(tmp / "optimize" / "optimize.json", {
        "views": "views", "fit_init": "fit-init", "model": "models/ict", "settings": {"iterations": 0, "weights": {}},
        "reference": {"group": "front", "frame": frames[0], "camera": "upright"},
        "shape": {"n_components": 0, "identity": []}, "albedo": None, "views_used": used, "final_losses": {},
        "identity_cosine": {"init": None, "final": None}, "timings": {},
        "files": {"mesh": "mesh.ply", "mesh_front": "mesh_front.ply", "renders": {}, "overlays": {}, "losses": "losses.json"}},
        "hifihead.optimize/1")
    (tmp / "rig").mkdir()
    artefacts.write_ply(tmp / "rig" / "neutral.ply", h.vertices, model.triangles)
    artefacts.write_json(tmp / "rig" / "rig.json", {"format": "hifihead.rig/2", "note": "test rig"})
    return masks


@pytest.fixture(scope="module")
def long_hair_case(model, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("long")
    h = _sim_head(model, "long_straight", seed=1)
    masks = _write_views(tmp, model, h)
    lib = tmp / "lib"
    library.build(model, ict_dir(), lib, styles.STYLES, resolution=64)
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp / "views"), str(tmp / "rig"), "--out", str(tmp / "hair"),
                                   "--library", str(lib), "--resolution", "128"])
    assert res.exit_code == 0, res.output
    return tmp, h, masks


def test_stage_on_long_hair(long_hair_case):
    tmp, h, masks = long_hair_case
    doc = artefacts.read_json(tmp / "hair" / "hair.json", "hifihead.hair/1")
    assert doc["length_class"] == "to_shoulders", doc["attributes"]
    assert doc["metrics"]["inside_vertices"] == 0 and 0 < doc["metrics"]["n_triangles"] <= 30000
    assert doc["fallback"] is None
    est = artefacts.read_image(tmp / "hair" / doc["files"]["masks"]["front"]) > 127
    iou = (est & masks["front"]).sum() / (est | masks["front"]).sum()
    assert iou > 0.5     # measured 0.8 on this case
    z = np.load(tmp / "hair" / "hair.npz")
    assert z["vertices"].dtype == np.float32 and z["triangles"].dtype == np.int32 and z["uv"].shape == (len(z["vertices"]), 2)
    rgba = artefacts.read_image(tmp / "hair" / "hair_albedo.png")
    assert rgba.shape == (128, 128, 4) and rgba[..., 3].max() > 200
    # with the true light the de-lit colour is near the strand albedo (measured 4 CIEDE2000)
    from hifihead.score.texture import ciede2000, linear_rgb_to_lab
    de = ciede2000(linear_rgb_to_lab(np.asarray(doc["colour"]["linear"])), linear_rgb_to_lab(h.hair.colour_linear))
    assert de < 12


def test_stage_from_the_head_folder(long_hair_case):
    """A complete-head folder (head.ply = the rig's neutral.ply) gives the rig folder's hair:
    the workflow runs hair beside the rig."""
    tmp, _, _ = long_hair_case
    head = tmp / "head"
    head.mkdir(exist_ok=True)
    shutil.copyfile(tmp / "rig" / "neutral.ply", head / "head.ply")
    (head / "head.json").write_text('{"format": "hifihead.head/2"}')
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp / "views"), str(head), "--out", str(tmp / "hair_h"),
                                   "--library", str(tmp / "lib"), "--resolution", "128"])
    assert res.exit_code == 0, res.output
    a, b = np.load(tmp / "hair" / "hair.npz"), np.load(tmp / "hair_h" / "hair.npz")
    assert len(a["vertices"]) > 0 and all(np.array_equal(a[k], b[k]) for k in a.files)


def test_stage_bald_fallbacks(long_hair_case, tmp_path):
    tmp, _, _ = long_hair_case
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "hair-library.json").write_text("{broken")
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp / "views"), str(tmp / "rig"), "--out", str(tmp_path / "out"),
                                   "--library", str(tmp_path / "lib"), "--resolution", "64"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "out" / "hair.json").read_text())
    assert doc["style"] == "bald" and "library" in doc["fallback"]
    assert len(np.load(tmp_path / "out" / "hair.npz")["vertices"]) == 0


def test_stage_bad_rig(long_hair_case, tmp_path):
    tmp, _, _ = long_hair_case
    (tmp_path / "rig").mkdir()
    (tmp_path / "rig" / "rig.json").write_text("{}")
    artefacts.write_ply(tmp_path / "rig" / "neutral.ply", np.zeros((10, 3)), np.array([[0, 1, 2]]))
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp / "views"), str(tmp_path / "rig"), "--out", str(tmp_path / "out"),
                                   "--optimize", str(tmp / "optimize")])
    assert res.exit_code == 2 and "neutral.ply" in res.output
    assert not (tmp_path / "out").exists()


def test_bald_head_comes_out_bald(model, tmp_path):
    h = _sim_head(model, "bald", seed=2)
    _write_views(tmp_path, model, h)
    lib = tmp_path / "lib"
    library.build(model, ict_dir(), lib, tuple(styles.BY_NAME[n] for n in ("bald", "buzz", "short")), resolution=64)
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp_path / "views"), str(tmp_path / "rig"), "--out", str(tmp_path / "hair"),
                                   "--library", str(lib), "--resolution", "64"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "hair" / "hair.json").read_text())
    assert doc["style"] == "bald" and doc["fallback"] is None, doc["attributes"]


def _run_stage(tmp, lib, out="hair"):
    res = CliRunner().invoke(cli, ["hair", "--model", ict_dir(), str(tmp / "views"), str(tmp / "rig"), "--out", str(tmp / out),
                                   "--library", str(lib), "--resolution", "64"])
    assert res.exit_code == 0, res.output
    return json.loads((tmp / out / "hair.json").read_text())


@pytest.fixture(scope="module")
def small_library(model, tmp_path_factory):
    lib = tmp_path_factory.mktemp("lib") / "lib"
    library.build(model, ict_dir(), lib, tuple(styles.BY_NAME[n] for n in ("bald", "buzz", "short", "long_straight")), resolution=64)
    return lib


def test_short_hair_front_view_is_seen(model, small_library, tmp_path):
    """Short hair in a front and a side view: the front mask is not empty (it used to be:
    the hair is a thin cap at the head's outline) and the head is not called bald."""
    h = _sim_head(model, "short", seed=4)
    masks = _write_views(tmp_path, model, h, frames=(0, 2))
    doc = _run_stage(tmp_path, small_library)
    assert doc["style"] != "bald", doc["attributes"]
    est = artefacts.read_image(tmp_path / "hair" / doc["files"]["masks"]["front"]) > 127
    iou = (est & masks["front"]).sum() / (est | masks["front"]).sum()
    assert iou > 0.3, iou          # measured 0.68


def test_bald_head_fitted_too_small_stays_bald(model, small_library, tmp_path):
    """A real bald scalp the fit leaves outside the head render (the fitted head 3 % smaller
    than the true one, as on the iPhone portrait) is skin, not hair."""
    h = _sim_head(model, "bald", seed=5)
    _write_views(tmp_path, model, h, frames=(0, 2))
    v = h.vertices
    centre = v.mean(0)
    artefacts.write_ply(tmp_path / "rig" / "neutral.ply", centre + 0.97 * (v - centre), model.triangles)
    doc = _run_stage(tmp_path, small_library)
    assert doc["style"] == "bald" and doc["fallback"] is None, doc["attributes"]
    assert doc["attributes"]["coverage"] < 0.08     # measured 0.025


def test_demo_hair_setting_matches_the_simulator():
    """config.yaml's demo.hair is one of 'synth capture --hair's styles (the schema lists them)."""
    from pathlib import Path

    import yaml
    root = Path(__file__).resolve().parents[1]
    schema = json.loads((root / "data_schema" / "config.schema.json").read_text())
    allowed = schema["properties"]["demo"]["properties"]["hair"]["enum"]
    assert set(allowed) == {"none", "random", *scalp_hair.STYLES}
    assert yaml.safe_load((root / "config.yaml").read_text())["demo"]["hair"] in scalp_hair.STYLES
