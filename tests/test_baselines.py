"""Fitting baselines (mean-face, oracle, nicp) on a small ray-cast scene with known truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import view_landmarks
from hifihead import artefacts
from hifihead.capture.camera import Intrinsics
from hifihead.fitting import baselines as B
from hifihead.fitting import landmarks as L
from hifihead.register import rigid
from hifihead.register.surface import Surface, submesh
from hifihead.render.raycast import raycast

K = Intrinsics(240, 320, 330.0, 330.0, 119.5, 159.5)


def _pose(yaw_deg: float, t=(0.0, 0.01, 0.42)) -> np.ndarray:
    """Model -> OpenCV camera (4, 4): y up / z out of the face -> y down / z forward."""
    M = np.eye(4)
    M[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    M[:3, 3] = t
    return M


def _write_scene(model, V: np.ndarray, out, yaws=(0.0, 28.0)) -> None:
    """views/ (select-frames layout: depth, landmarks, front_to_view) and truth/ of shape V."""
    table = L.mediapipe_table()
    tri = model.triangles[[p["triangle"] for p in table["points"]]]
    bary = np.array([p["bary"] for p in table["points"]])
    mp = L.points_on(V, tri, bary)
    views, frames = [], []
    front = None
    for i, yaw in enumerate(yaws):
        group = "front" if i == 0 else f"v{i}"
        P = _pose(yaw)
        front = P if front is None else front
        frag = raycast(rigid.apply(P, V), model.triangles, K)
        (out / "views" / group).mkdir(parents=True)
        artefacts.write_exr(out / "views" / group / "depth.exr", frag.depth)
        views.append({
            "group": group, "frame": i, "color": f"{group}/color.png", "depth": f"{group}/depth.exr",
            "color_intrinsics": K.to_json(), "depth_intrinsics": K.to_json(),
            **view_landmarks(rigid.apply(P, mp), frag.depth, K),
            "rough_pose": {"yaw_deg": yaw, "pitch_deg": 0.0, "roll_deg": 0.0, "model_to_camera": P.reshape(-1),
                           "residual_px": 1.0},
            "front_to_view": (P @ np.linalg.inv(front)).reshape(-1),
            "relative_pose_method": "identity", "blur_score": 100.0, "rigidity": None})
        frames.append({"index": i, "timestamp": i / 30, "model_to_camera": P.reshape(-1).tolist(), "yaw_deg": yaw,
                       "pitch_deg": 0.0, "roll_deg": 0.0, "blurred": False, "eyes_closed": False,
                       "mouth_open": False})
    artefacts.write_json(out / "views" / "views.json", {
        "capture": "capture", "model": "models/ict", "mode": "stills", "rotation_to_upright_applied": 0,
        "groups_found": [v["group"] for v in views], "groups_missing": [], "landmark_scheme": "mediapipe478",
        "views": views}, "hifihead.views/1")
    (out / "truth").mkdir()
    artefacts.write_ply(out / "truth" / "mesh.ply", V, model.triangles)
    (out / "truth" / "face_vertices.json").write_text(json.dumps(list(map(int, model.vertex_sets["face_narrow"]))))
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    artefacts.write_json(out / "truth" / "truth.json", {
        "capture": "../capture", "head": {"kind": "population", "source": "test"}, "mesh": "mesh.ply",
        "landmarks68": V[lm68].tolist(), "face_vertices": "face_vertices.json", "albedo": None,
        "intrinsics": K.to_json(), "rotation_to_upright": 0, "frames": frames}, "hifihead.capture-truth/1")


def _face_error_mm(model, pred: np.ndarray, pred_tris: np.ndarray, V: np.ndarray) -> float:
    """Mean distance (mm) of the true face vertices (front camera frame) to a predicted surface."""
    gt = rigid.apply(_pose(0.0), V[np.asarray(model.vertex_sets["face_narrow"])])
    return 1e3 * float(Surface(pred, pred_tris).closest(gt).distance.mean())


@pytest.fixture(scope="module")
def scene(ict_model, tmp_path_factory):
    """A head of random identity (in the basis) seen from the front and 28 deg to the side."""
    rng = np.random.default_rng(11)
    c = rng.standard_normal(ict_model.identity.shape[0]) * 0.8
    V = ict_model.shape(c).astype(np.float64)
    out = tmp_path_factory.mktemp("baseline_scene")
    _write_scene(ict_model, V, out)
    return out, V, c


def test_depth_mesh_grid_and_jumps():
    Kd = Intrinsics(6, 5, 10.0, 10.0, 2.5, 2.0)
    depth = np.full((5, 6), 0.5)
    pts, tris = B.depth_mesh(depth, Kd)
    assert len(pts) == 30 and len(tris) == 2 * 4 * 5
    # back-projection: pixel (u, v) at depth z -> ((u - cx) z / fx, (v - cy) z / fy, z)
    assert np.allclose(pts[7], [(1 - 2.5) * 0.05, (1 - 2.0) * 0.05, 0.5])
    depth[:, 3:] = 0.6           # a 10 cm step: no triangle may bridge it
    depth[0, 0] = 0.0            # a hole
    pts, tris = B.depth_mesh(depth, Kd, max_jump=0.01)
    assert len(pts) == 29
    z = pts[tris][..., 2]
    assert len(tris) > 0 and (z.max(axis=1) - z.min(axis=1) <= 0.01).all()


def test_mean_face_recovers_a_scaled_mean(ict_model, tmp_path):
    """A head that is the mean face scaled by 1.04: the similarity finds the scale and the
    placement, so the aligned mean lies on the head (and the landmarks alone do worse)."""
    V = ict_model.mean.astype(np.float64) * 1.04
    _write_scene(ict_model, V, tmp_path, yaws=(0.0,))
    views = B.load_views(tmp_path / "views")
    res = B.mean_face(views, ict_model)
    assert res.info["scale"] == pytest.approx(1.04, abs=0.006)
    err = _face_error_mm(ict_model, res.vertices, res.triangles, V)
    lm_only = rigid.apply(np.asarray(res.info["landmark_similarity"]).reshape(4, 4), ict_model.mean)
    err_lm = _face_error_mm(ict_model, lm_only, ict_model.triangles, V)
    assert err < 0.3 and err < err_lm


def test_oracle_recovers_a_shape_in_the_span(ict_model, scene):
    out, V, c = scene
    views = B.load_views(out / "views")
    res = B.oracle(views, ict_model, out / "truth")
    assert _face_error_mm(ict_model, res.vertices, res.triangles, V) < 0.05
    assert res.info["mean_abs_mm_history"][-1] < 0.05
    # the face region pins the coefficients that shape it: the fitted face equals the true one
    face = np.asarray(ict_model.vertex_sets["face_narrow"])
    rebuilt = ict_model.shape(res.coefficients.astype(np.float32))[face]
    assert np.abs(rebuilt - V[face]).max() < 5e-4


def test_oracle_is_the_basis_limit_off_the_span(ict_model, tmp_path):
    """A bump the basis cannot make: the oracle fits the rest and leaves the bump, so it does
    much better than the mean face but not perfectly."""
    rng = np.random.default_rng(5)
    V = ict_model.shape(rng.standard_normal(ict_model.identity.shape[0]) * 0.8).astype(np.float64)
    nose = V[np.asarray(ict_model.vertex_sets["landmarks68"])[30]]
    V[:, 2] += 0.003 * np.exp(-((V[:, :2] - nose[:2] - [0.02, -0.02]) ** 2).sum(axis=1) / (2 * 0.008 ** 2))
    _write_scene(ict_model, V, tmp_path, yaws=(0.0,))
    views = B.load_views(tmp_path / "views")
    o = B.oracle(views, ict_model, tmp_path / "truth")
    m = B.mean_face(views, ict_model)
    e_o = _face_error_mm(ict_model, o.vertices, o.triangles, V)
    e_m = _face_error_mm(ict_model, m.vertices, m.triangles, V)
    assert 0.02 < e_o < 0.5 * e_m


def test_nicp_fits_the_fused_depth_better_than_the_mean(ict_model, scene):
    out, V, _ = scene
    views = B.load_views(out / "views")
    fused, tris, counts = B.fused_depth(views, Surface(*_placed_face(ict_model, V)), crop_m=0.02)
    assert [c["group"] for c in counts] == ["front", "v1"] and all(c["triangles"] > 1000 for c in counts)
    # the side view's depth lands on the head in the front frame (front_to_view inverted right)
    side = fused[tris[counts[0]["triangles"]:].ravel()]
    truth = Surface(rigid.apply(_pose(0.0), V), ict_model.triangles)
    assert np.median(truth.closest(side).distance) < 2e-4
    # a short schedule (the default takes ~2 min); the fit still closes most of the gap
    res = B.nicp_baseline(views, ict_model, schedule=((50.0, 5.0), (2.0, 0.0)), max_inner=4,
                          max_distance=0.003)
    m = B.mean_face(views, ict_model)
    e_n = _face_error_mm(ict_model, res.vertices, res.triangles, V)
    e_m = _face_error_mm(ict_model, m.vertices, m.triangles, V)
    assert e_n < 0.7 * e_m
    assert len(res.vertices) == len(ict_model.vertex_sets["face_narrow"])


def _placed_face(model, V):
    idx, tris = submesh(model.triangles, np.asarray(model.vertex_sets["face_narrow"]), model.n_vertices)
    return rigid.apply(_pose(0.0), V[idx]), tris


def test_baseline_cli_writes_a_scorable_mesh(ict_model_dir, scene, tmp_path, run_cli):
    out, _, _ = scene
    res = run_cli("baseline", "oracle", out / "views", "--out", tmp_path / "o", "--model", ict_model_dir,
                  "--truth", out / "truth")
    assert res.exit_code == 0, res.output
    doc = artefacts.read_json(tmp_path / "o" / "baseline.json", "hifihead.baseline/1")
    assert doc["kind"] == "oracle" and len(doc["identity"]) == 100 and doc["reference_frame"] == 0
    assert json.loads((tmp_path / "o" / "mesh_front.json").read_text()) == {"reference_frame": 0, "camera": "upright"}
    res = run_cli("score", "geometry", tmp_path / "o" / "mesh_front.ply", "--truth", out / "truth",
                  "--out", tmp_path / "s")
    assert res.exit_code == 0, res.output
    score = artefacts.read_json(tmp_path / "s" / "geometry-score.json")
    assert score["results"]["before"]["gt_to_pred"]["mean"] < 0.05


def test_baseline_cli_input_errors(ict_model_dir, scene, tmp_path, run_cli):
    out, _, _ = scene
    res = run_cli("baseline", "oracle", out / "views", "--out", tmp_path / "o", "--model", ict_model_dir)
    assert res.exit_code == 2 and "--truth" in res.output + (res.stderr or "")
    res = run_cli("baseline", "mean-face", tmp_path / "nope", "--out", tmp_path / "m", "--model", ict_model_dir)
    assert res.exit_code == 2 and "views.json" in res.output + (res.stderr or "")
    assert not (tmp_path / "o").exists() and not (tmp_path / "m").exists()
