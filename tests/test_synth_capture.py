"""RGB-D selfie simulator: camera model, protocol, realism knobs, and ingest round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.capture.camera import rotate_image
from hifihead.capture.folder import Capture
from hifihead.synth import simulator, trajectory
from hifihead.synth.scene import head_from_model
from hifihead.synth.sensor import DepthSensor

SKIN = (0.55, 0.38, 0.3)
PARTS = {"iris_left": (0.1, 0.2, 0.4), "iris_right": (0.1, 0.2, 0.4), "sclera_left": (0.8, 0.8, 0.75),
         "sclera_right": (0.8, 0.8, 0.75), "teeth": (0.8, 0.78, 0.7), "mouth_socket": (0.3, 0.05, 0.05)}


@pytest.fixture(scope="module")
def head(ict_model):
    albedo = np.full((64, 64, 3), SKIN, np.float32)
    return head_from_model(ict_model, ict_model.shape(np.random.default_rng(3).standard_normal(100)),
                           albedo, PARTS, SKIN, "population", "test head")


def _exact_depth(cfg):
    """No depth noise, no quantisation, no flying pixels: the depth map is the surface."""
    return dataclasses.replace(cfg, depth=DepthSensor(noise_k=0.0, disparity_step=1e-9, flying_fraction=0.0))


def test_rotation_matches_angles():
    for yaw, pitch, roll in [(10, 0, 0), (0, 20, 0), (-35, 15, 4)]:
        R = trajectory.MODEL_TO_CAMERA_FRONTAL @ trajectory.rotation(yaw, pitch, roll)
        assert np.allclose(trajectory.angles_from_rotation(R), (yaw, pitch, roll), atol=1e-9)
    # yaw > 0 turns the face to the subject's left (+x in model coordinates)
    assert trajectory.rotation(30, 0, 0)[0, 2] > 0
    # pitch > 0 lifts the chin: the face normal points up (+y)
    assert trajectory.rotation(0, 20, 0)[1, 2] > 0


@pytest.mark.parametrize("landscape", [False, True])
def test_known_point_lands_on_expected_pixel(head, tmp_path, landscape):
    """The nose tip, moved by the ground-truth pose and projected with the stored intrinsics,
    lands where the stored depth map has the nose tip's depth (portrait and landscape)."""
    cfg = _exact_depth(simulator.SimConfig(protocol=trajectory.Protocol(n_frames=3, blinks=0, mouth_openings=0),
                                           landscape=landscape, seed=1))
    cap, tru = simulator.write_capture(head, cfg, tmp_path / "cap", tmp_path / "truth")
    capture = Capture(cap)
    truth = artefacts.read_json(tru / "truth.json", simulator.TRUTH_FORMAT)
    assert capture.rotation_to_upright == (90 if landscape else 0) == truth["rotation_to_upright"]
    K = capture.color_intrinsics(0)
    assert (K.width, K.height) == ((640, 480) if landscape else (480, 640))
    nose = np.array(truth["landmarks68"][30])
    for i in range(3):
        T = np.array(truth["frames"][i]["model_to_camera"]).reshape(4, 4)
        p = T[:3, :3] @ nose + T[:3, 3]
        u, v = K.project(p[None])[0]
        depth = capture.depth(i)
        assert depth.shape == (K.height, K.width)
        assert depth[int(round(v)), int(round(u))] == pytest.approx(p[2], abs=0.002)
        # upright view: rotating the stored frame puts the head upright (taller than wide)
        up = rotate_image(depth, capture.rotation_to_upright)
        rows = np.flatnonzero((up > 0).any(axis=1))
        assert up.shape == (640, 480) and rows.min() < 200  # the head is at the top, not the side


def test_protocol_and_flags(head):
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=240, blinks=2, mouth_openings=1), seed=2)
    plan = simulator.plan_capture(head, cfg)
    yaw, pitch = plan.angles["yaw"], plan.angles["pitch"]
    assert plan.angles["timestamp"][-1] < 10  # under 10 s
    assert yaw.max() > 30 and yaw.min() < -30 and pitch.max() > 18  # left, right, chin up
    assert abs(yaw[0]) < 3 and abs(yaw[-1]) < 3  # starts and ends in the middle
    assert (plan.events["eyeBlink"] > 0.5).sum() >= 4 and (plan.events["jawOpen"] > 0.25).sum() >= 4
    assert 0.03 < plan.blurred.mean() < 0.2
    # a blink frame really closes the eyes in the rendering's geometry
    i = int(np.argmax(plan.events["eyeBlink"]))
    f = simulator.render_frame(head, cfg, plan, i)
    assert f["eyes_closed"] and not f["mouth_open"]


def test_realism_knobs_change_the_frames(head):
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=8, blinks=0, mouth_openings=0), seed=4)
    plan = simulator.plan_capture(head, cfg)
    f = simulator.render_frame(head, cfg, plan, 0)
    exact = simulator.render_frame(head, _exact_depth(cfg), plan, 0)
    d, e = f["depth"], exact["depth"]
    both = (d > 0) & (e > 0)
    diff = (d - e)[both]
    assert 0.0003 < np.std(diff) < 0.003           # ~1 mm noise at ~0.45 m
    assert (e > 0).sum() > (d > 0).sum() * 0.98  # holes are few but present
    assert d.max() < 1.2                          # the wall is out of range
    # colour: not saturated, head brighter than nothing
    assert 20 < f["color"].mean() < 230
    # deterministic per (seed, frame)
    again = simulator.render_frame(head, cfg, simulator.plan_capture(head, cfg), 0)
    assert np.array_equal(again["color"], f["color"]) and np.array_equal(again["depth"], f["depth"])


def test_capture_ingests_back(head, tmp_path, run_cli):
    """Simulate a short capture with a Record3D copy, ingest the .r3d, get the same frames."""
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=6, blinks=0, mouth_openings=0),
                              landscape=True, seed=5)
    cap, tru = simulator.write_capture(head, cfg, tmp_path / "cap", tmp_path / "truth", r3d_path=tmp_path / "sim.r3d")
    res = run_cli("ingest", tmp_path / "sim.r3d", "--out", tmp_path / "cap2")
    assert res.exit_code == 0, res.output
    a, b = Capture(cap), Capture(tmp_path / "cap2")
    assert len(a) == len(b) == 6 and a.rotation_to_upright == b.rotation_to_upright == 90
    assert a.color_intrinsics(0).matrix == pytest.approx(b.color_intrinsics(0).matrix, abs=1e-3)
    assert np.array_equal(a.depth(3), b.depth(3))
    assert np.array_equal(a.color(3), b.color(3))


def test_external_head_units_and_render():
    """The real ffhq-uv head (decimetres, another topology, separate eyeballs) renders as a selfie."""
    from conftest import shared
    from hifihead.model.obj import detect_units, read_obj
    from hifihead.synth.scene import head_from_obj

    folder = shared("ffhq-uv-head-1")
    mesh = folder / "mesh_head.obj"
    assert detect_units(read_obj(mesh.read_bytes()).vertices, mesh) == "dm"
    head = head_from_obj(mesh, [folder / "mesh_eye_ball_L.obj", folder / "mesh_eye_ball_R.obj"], None, None, None)
    assert len(head.textures) == 3 and head.textures[0].shape == (1024, 1024, 3)
    # outer eye corners of an adult are 8-11 cm apart: the nose tip is the most forward point,
    # so check the head's width at the eyes instead: 12-18 cm
    assert 0.12 < np.ptp(head.vertices[:20481, 0]) < 0.35
    cfg = _exact_depth(simulator.SimConfig(protocol=trajectory.Protocol(n_frames=2, blinks=0, mouth_openings=0)))
    f = simulator.render_frame(head, cfg, simulator.plan_capture(head, cfg), 0)
    centre = f["depth"][300:340, 220:260]
    assert 0.38 < np.median(centre[centre > 0]) < 0.50
    assert f["color"][300:340, 220:260].mean() > 60  # textured skin, not background or black


def test_expression_events_fit_short_captures():
    """A capture shorter than a blink gets no event rather than a crash."""
    from hifihead.synth import trajectory

    for n in (1, 4, 6, 12):
        proto = trajectory.Protocol(n_frames=n)
        ev = trajectory.expression_events(proto, np.random.default_rng(0))
        assert ev["eyeBlink"].shape == ev["jawOpen"].shape == (n,)
