"""hifihead rig: the 52 ARKit targets of a completed head, their geometry and the folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.model import package
from hifihead.rig import arkit, build, measures
from hifihead.rig.anatomy import anatomy, expression
from hifihead.rig.pipeline import run

from conftest import REPO



@pytest.fixture(scope="module")
def model_dir(request) -> Path:
    """The repository's ICT package when built, else one imported from the shared data."""
    built = REPO / "models" / "ict"
    return built if (built / "model.json").is_file() else request.getfixturevalue("ict_model_dir")


@pytest.fixture(scope="module")
def model(model_dir):
    return package.load(model_dir)


def write_head(folder: Path, vertices: np.ndarray, model, pivot: bool = True) -> Path:
    """A complete-head folder as its schema describes it (head.json, head.ply), for a head of
    the model topology. Eye centres: sphere fits of the eyeballs."""
    folder.mkdir(parents=True, exist_ok=True)
    anat = anatomy(model)
    artefacts.write_ply(folder / "head.ply", vertices, model.triangles)
    eye = {}
    for side in ("left", "right"):
        c, r = measures.sphere_fit(vertices[anat.eyeball[side]])
        eye[f"eyeball_{side}"] = {"centre": c.tolist(), "radius_m": r, "transform": np.eye(4).ravel().tolist()}
    teeth = {"transform": np.eye(4).ravel().tolist(), "pivot": build.derive_pivot(model, anat, vertices).tolist()}
    doc = {"format": "hifihead.head/2", "model": "models/ict", "identity": [],
           "reference": {"group": "front", "frame": 0, "camera": "upright",
                         "model_to_camera": np.eye(4).ravel().tolist()},
           "parts": {**eye, "teeth_upper": teeth, "teeth_lower": teeth if pivot else {"transform": teeth["transform"]}},
           "iris": {"colour_linear": [0.1, 0.08, 0.05], "radius_mm": 6.0, "angular_radius_deg": 30.0},
           "metrics": {"face_change_mm": 0.0, "seam_angle_deg_max": 0.0,
                       "eye_penetration_mm": {"neutral": 0.0, "blink": 0.0}, "teeth_outside_lips": 0},
           "timings": {}}
    (folder / "head.json").write_text(json.dumps(doc))
    return folder


def far_head(model, seed: int, sigma: float = 2.5) -> np.ndarray:
    """A head far from the mean: the first 20 identity modes at +-sigma (random signs)."""
    rng = np.random.default_rng(seed)
    c = rng.standard_normal(len(model.identity))
    c[:20] = sigma * rng.choice([-1.0, 1.0], 20)
    return model.shape(c)


def test_names_in_arkit_order_and_sources_exist(model):
    assert len(arkit.ARKIT_NAMES) == 52 == len(set(arkit.ARKIT_NAMES))
    assert arkit.ARKIT_NAMES[0] == "eyeBlinkLeft" and arkit.ARKIT_NAMES[-1] == "tongueOut"
    assert arkit.ARKIT_NAMES.index("jawOpen") == 17 and arkit.ARKIT_NAMES.index("browDownLeft") == 41
    table = arkit.name_table()
    assert table["browInnerUp"].ict == ("browInnerUp_L", "browInnerUp_R") and table["browInnerUp"].how == "merged"
    assert table["tongueOut"].ict is None and table["tongueOut"].how == "authored"
    assert table["mouthLeft"].ict == ("mouthLeft",) and table["eyeBlinkLeft"].ict == ("eyeBlink_L",)
    for s in table.values():
        assert s.ict is None or set(s.ict) <= set(model.expression_names)


def test_ict_left_is_the_subjects_left(model):
    # model x points to the subject's left: ICT's _L shapes must move x > 0 (ARKit's Left)
    mean = model.mean.astype(np.float64)
    for name in ("eyeBlink_L", "mouthSmile_L", "browDown_L", "cheekSquint_L"):
        d = np.linalg.norm(expression(model, name), axis=1)
        assert (mean[:, 0] * d).sum() / d.sum() > 0.01, name


def test_anatomy_sets(model):
    a = anatomy(model)
    assert len(a.lower_teeth) + len(a.upper_teeth) == len(model.vertex_sets["teeth"])
    assert set(a.tongue) <= set(model.vertex_sets["gums_tongue"]) and 300 < len(a.tongue) < 700
    mean = model.mean.astype(np.float64)
    assert mean[a.lower_teeth, 1].mean() < mean[a.upper_teeth, 1].mean()        # lower teeth are lower
    assert np.all(a.jaw_weight[a.tongue] > 0.9)
    assert mean[a.upper_lid["left"], 1].mean() > mean[a.lower_lid["left"], 1].mean()


def test_deformation_transfer_reproduces_the_source_on_itself(model):
    from hifihead.rig import transfer
    a = anatomy(model)
    mean = model.mean.astype(np.float64)
    names = ["jawOpen", "eyeBlink_L", "mouthSmile_R"]
    e = np.stack([expression(model, n) for n in names])
    held = transfer.still_vertices(np.asarray(model.expressions))
    u = transfer.prepare(mean, a.skin_triangles, held).solve(mean, mean[None] + e)
    assert np.abs(u[:, a.skin] - e[:, a.skin]).max() < 1e-5      # measured 1.5e-6 m


@pytest.fixture(scope="module")
def far_rigs(model):
    v = far_head(model, 3)
    a = anatomy(model)
    centres = {s: measures.sphere_fit(v[a.eyeball[s]])[0] for s in ("left", "right")}
    return v, centres, {m: build.build(model, v, m, centres) for m in build.METHODS}


def test_eyelook_is_an_exact_rotation(model, far_rigs):
    v, centres, rigs = far_rigs
    a = anatomy(model)
    r = rigs["deformation-transfer"]
    idx = a.eyeball["left"]
    moved = v[idx] + r.target("eyeLookUpLeft")[idx]
    # distances to the centre kept, and the forward axis turned up by GAZE_DEG["Up"]
    assert np.abs(np.linalg.norm(moved - centres["left"], axis=1) - np.linalg.norm(v[idx] - centres["left"], axis=1)).max() < 1e-6
    rot = build.gaze_rotation("eyeLookUpLeft")
    assert np.degrees(np.arcsin((rot @ [0, 0, 1])[1])) == pytest.approx(arkit.GAZE_DEG["Up"])
    out = build.gaze_rotation("eyeLookOutLeft") @ [0, 0, 1]
    assert out[0] > 0 and (build.gaze_rotation("eyeLookOutRight") @ [0, 0, 1])[0] < 0    # away from the nose
    assert np.abs(r.target("eyeLookUpLeft")[a.eyeball["right"]]).max() == 0
    # the lids keep ICT's eyeLook motion
    assert np.abs(r.target("eyeLookUpLeft")[a.upper_lid["left"]]).max() > 1e-3


def test_jaw_moves_lower_set_rigidly(model, far_rigs):
    v, _, rigs = far_rigs
    a = anatomy(model)
    t = rigs["additive"].target("jawOpen").astype(np.float64)
    from hifihead.register.rigid import umeyama, apply
    fit = umeyama(v[a.lower_teeth], v[a.lower_teeth] + t[a.lower_teeth], scale=False)
    assert np.abs(apply(fit, v[a.lower_teeth]) - (v[a.lower_teeth] + t[a.lower_teeth])).max() < 2e-6
    assert np.abs(t[a.upper_teeth]).max() == 0
    assert np.linalg.norm(t[a.lower_teeth], axis=1).max() > 0.02              # ICT opens ~40 mm
    assert np.abs(rigs["additive"].target("mouthSmileLeft")[a.lower_teeth]).max() == 0


def test_merged_and_tongue(model, far_rigs):
    v, _, rigs = far_rigs
    a = anatomy(model)
    r = rigs["additive"]
    e = expression(model, "browInnerUp_L") + expression(model, "browInnerUp_R")
    assert np.abs(r.target("browInnerUp")[a.skin] - e[a.skin]).max() < 1e-6
    tongue = r.target("tongueOut")
    assert np.abs(np.delete(tongue, a.tongue, axis=0)).max() == 0
    tip = v[a.tongue, 2].argmax()
    assert tongue[a.tongue][tip, 2] > 0.02                                       # pushed forward >= 20 mm
    root = v[a.tongue, 2].argmin()
    assert np.abs(tongue[a.tongue][root]).max() == 0


def test_far_head_lids_close_and_lips_seal(model, far_rigs):
    from hifihead.rig.evaluate import rig_metrics
    from hifihead.rig.pipeline import DEFAULT_METHOD
    v, _, rigs = far_rigs
    m = {k: rig_metrics(model, r, v) for k, r in rigs.items()}
    chosen = m[DEFAULT_METHOD]
    assert max(chosen["lid_gap_mm"].values()) <= 0.5          # measured 0.0 / 0.1
    assert chosen["lip_gap_mm"]["mouthClose"] <= 0.6            # measured 0.29
    assert chosen["eye_penetration_mm"]["eyeBlinkLeft"] <= 0.3
    # why the additive basis is the default: transferred shapes seal the lips worse
    assert m["additive"]["lip_gap_mm"]["mouthClose"] < m["deformation-transfer"]["lip_gap_mm"]["mouthClose"]


def test_stage_writes_the_folder(model, model_dir, tmp_path):
    head = write_head(tmp_path / "head", far_head(model, 5, 2.0), model, pivot=False)
    out = tmp_path / "rig"
    doc = run(head, out, model_dir)
    assert sorted(p.name for p in out.iterdir()) == ["neutral.ply", "rig.json", "targets.npy"]
    t = np.load(out / "targets.npy")
    assert t.shape == (52, model.n_vertices, 3) and t.dtype == np.float32
    assert doc["targets"] == list(arkit.ARKIT_NAMES) and len(doc["name_table"]) == 52
    assert any("no jaw pivot" in n for n in doc["notes"])
    n = artefacts.read_ply(out / "neutral.ply")
    assert len(n["vertices"]) == model.n_vertices and len(n["faces"]) == len(model.triangles)
    artefacts.read_json(out / "rig.json", "hifihead.rig/2")


def test_bad_input_one_error_line_nothing_written(model, model_dir, tmp_path, run_cli):
    out = tmp_path / "rig"
    r = run_cli("rig", tmp_path / "missing", "--out", out, "--model", model_dir)
    assert r.exit_code == 2 and r.output.startswith("error:") and r.output.strip().count("\n") == 0
    short = write_head(tmp_path / "short", model.mean.astype(np.float64), model)
    artefacts.write_ply(short / "head.ply", model.mean[:1000], None)
    r = run_cli("rig", short, "--out", out, "--model", model_dir)
    assert r.exit_code == 2 and "1000 vertices" in r.output and r.output.strip().count("\n") == 0
    empty = tmp_path / "empty_model"
    empty.mkdir()
    r = run_cli("rig", short, "--out", out, "--model", empty)
    assert r.exit_code == 2 and r.output.startswith("error:")
    # a model package of another topology (a 4-vertex tetrahedron, one expression)
    tet = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    tri = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], np.int32)
    other = package.MorphableModel(
        mean=tet, triangles=tri, uv=np.zeros((4, 2), np.float32), triangle_uv=tri, triangle_part=np.zeros(4, np.int16),
        polygon_of_triangle=np.arange(4, dtype=np.int32), part_names=["face"], identity=np.zeros((1, 4, 3), np.float32),
        expressions=np.zeros((1, 4, 3), np.float32), expression_names=["smile"], vertex_sets=model.vertex_sets,
        regions={}, symmetry=np.arange(4, dtype=np.int32),
        manifest={**model.manifest, "n_vertices": 4, "n_triangles": 4,
                  "expressions": {**model.manifest["expressions"], "count": 1, "names": ["smile"], "arkit_names": [None]}})
    package.save(other, tmp_path / "tet", {})
    r = run_cli("rig", short, "--out", out, "--model", tmp_path / "tet")
    assert r.exit_code == 2 and "not ICT's topology" in r.output and r.output.strip().count("\n") == 0
    assert not out.exists()
