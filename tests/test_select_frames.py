"""select-frames on simulated captures with ground truth, stills, real portraits and bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from hifihead import artefacts
from hifihead.capture.camera import rotation_matrix
from hifihead.capture.folder import Capture
from hifihead.frames import landmarks as L
from hifihead.frames import rigid
from hifihead.frames.depth import fill_enclosed_holes, preprocess, remove_flying_pixels
from hifihead.frames.settings import Depth, Settings
from hifihead.frames.simulated import blank_capture, sim_head, stills_capture
from hifihead.synth import simulator, trajectory

from conftest import shared

GROUPS = {g.name: g for g in Settings().groups}


@pytest.fixture(scope="module")
def video(ict_model, ict_model_dir, tmp_path_factory):
    """A complete 90-frame protocol capture (left, right, chin up, 2 blinks, a mouth opening,
    ~10 % blurred frames) of a population head when the synth package has them, stored in
    landscape like a TrueDepth video; simulated once."""
    tmp = tmp_path_factory.mktemp("select_frames")
    head = sim_head(ict_model, ict_model_dir, 3, tmp)
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=90), landscape=True, seed=3)
    cap, tru = simulator.write_capture(head, cfg, tmp / "capture", tmp / "truth", workers=2)
    return cap, artefacts.read_json(tru / "truth.json", simulator.TRUTH_FORMAT), tmp


@pytest.fixture(scope="module")
def video_views(video, ict_model_dir):
    from click.testing import CliRunner

    from hifihead.cli import cli
    cap, truth, tmp = video
    out = tmp / "views"
    res = CliRunner().invoke(cli, ["select-frames", str(cap), "--out", str(out), "--model", str(ict_model_dir)],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return out, artefacts.read_json(out / "views.json", "hifihead.views/1"), \
        artefacts.read_json(out / "report.json", "hifihead.select-frames-report/1")


def _upright_truth(truth):
    P = np.eye(4)
    P[:3, :3] = rotation_matrix(truth["rotation_to_upright"])
    return {f["index"]: P @ np.array(f["model_to_camera"]).reshape(4, 4) for f in truth["frames"]}


def test_video_selects_all_groups_inside_their_windows(video, video_views):
    _, truth, _ = video
    out, views, report = video_views
    assert views["groups_found"] == ["front", "left", "right", "up"] and views["groups_missing"] == []
    frames = {f["index"]: f for f in truth["frames"]}
    for v in views["views"]:
        t = frames[v["frame"]]
        assert GROUPS[v["group"]].contains(t["yaw_deg"], t["pitch_deg"]), (v["group"], t["yaw_deg"], t["pitch_deg"])
        assert not (t["blurred"] or t["eyes_closed"] or t["mouth_open"]), (v["group"], t)
        assert (out / v["color"]).is_file() and (out / v["depth"]).is_file()
    assert (out / "contact_sheet.png").is_file()
    assert report["counts"]["faces"] == len(truth["frames"])
    assert set(report["timings_s"]) >= {"landmarks", "screening", "depth", "selection", "output", "total"}


def test_video_screening_catches_blinks_and_open_mouths(video, video_views):
    """Every eyes-closed / mouth-open frame the simulator made is screened out (or never a
    candidate), and the report says why."""
    _, truth, _ = video
    _, _, report = video_views
    rep = {f["index"]: f for f in report["frames"]}
    for t in truth["frames"]:
        reasons = rep[t["index"]]["reasons"]
        if t["eyes_closed"] and rep[t["index"]]["status"] != "not_kept":
            assert reasons and rep[t["index"]]["status"] == "rejected", (t["index"], reasons)
        if t["eyes_closed"] or t["mouth_open"]:
            assert rep[t["index"]]["status"] != "selected", (t["index"], reasons)
        if t["mouth_open"]:
            assert reasons, (t["index"], reasons)
    assert report["counts"]["by_reason"].get("eyes_closed", 0) >= 1
    assert report["counts"]["by_reason"].get("mouth_open", 0) >= 5


def _pose_errors(est: np.ndarray, gt: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """Rotation error (deg) of an estimated relative pose and the displacement (m) it gives a
    point at the face, against the true pose (both 4x4, front camera -> view camera)."""
    rot = rigid.rotation_angle_deg(est[:3, :3] @ gt[:3, :3].T)
    return rot, float(np.linalg.norm((est[:3, :3] - gt[:3, :3]) @ point + est[:3, 3] - gt[:3, 3]))


def test_video_relative_poses_match_ground_truth(video, video_views):
    _, truth, _ = video
    _, views, _ = video_views
    T = _upright_truth(truth)
    front = views["views"][0]
    assert front["group"] == "front" and np.allclose(np.array(front["front_to_view"]).reshape(4, 4), np.eye(4))
    centre = T[front["frame"]][:3, 3]            # the head's origin in the front camera
    for v in views["views"][1:]:
        gt = T[v["frame"]] @ np.linalg.inv(T[front["frame"]])
        est = np.array(v["front_to_view"]).reshape(4, 4)
        rot, at_face = _pose_errors(est, gt, centre)
        # achieved: <= 0.25 deg, <= 0.34 mm at the face (ICP off: ~2 deg)
        assert rot < 0.75, v["group"]
        assert at_face < 0.001, v["group"]
        assert v["rigidity"]["inlier_fraction"] >= 0.6


def test_video_views_depth_is_fused_with_neighbouring_frames(video, video_views):
    """Each view's depth is fused with its neighbours in time and is closer to the exact depth
    of the head than its own frame's."""
    from hifihead.capture.camera import Intrinsics
    from hifihead.frames.depth import preprocess, register_to_color
    from hifihead.render.raycast import raycast
    cap_dir, truth, tmp = video
    out, views, _ = video_views
    cap = Capture(cap_dir)
    mesh = artefacts.read_ply(tmp / "truth" / truth["mesh"])
    T = _upright_truth(truth)
    ratios = []
    for v in views["views"]:
        fus = v["depth_fusion"]
        assert fus["frames_used"] >= 3 and fus["samples_per_pixel"] > 2, (v["group"], fus)
        K = Intrinsics.from_json(v["depth_intrinsics"])
        P = T[v["frame"]]
        exact = raycast((mesh["vertices"] @ P[:3, :3].T + P[:3, 3]).astype(np.float32), mesh["faces"], K).depth
        exact = exact.reshape(K.height, K.width)
        i = v["frame"]
        own, _ = register_to_color(cap.depth(i), cap.depth_intrinsics(i), cap.color_intrinsics(i), cap.rotation_to_upright)
        assert fus["bilateral"] is True                          # the default: filtered frames fused
        assert v["depth_blur_px"] == pytest.approx(0.983, abs=1e-3)   # the filter's blur, for optimize
        own = preprocess(own, Settings().depth)
        fused = artefacts.read_exr(out / v["depth"])
        both = (fused > 0) & (own > 0) & np.isfinite(exact)
        e_own, e_fused = (np.abs(d - exact)[both] for d in (own, fused))
        near = e_own < 0.005                                      # the face, not its silhouette
        ratios.append(np.median(e_fused[near]) / np.median(e_own[near]))
    # achieved: 0.47-0.50 of the own frame's median error, 0.74 on the left view (a 90-frame
    # capture turns three times as fast between frames as a 240-frame one); with unfiltered
    # frames (fusion.bilateral false) 0.44-0.46 / 0.63 of the unfiltered frame's
    assert max(ratios) < 0.9 and np.mean(ratios) < 0.7, ratios


def test_video_views_are_upright_and_consistent(video, video_views):
    """Landscape storage: the output is upright (portrait) with upright intrinsics, and the
    lifted 3D landmarks project back onto the 2D ones."""
    cap, _, _ = video
    out, views, _ = video_views
    assert Capture(cap).rotation_to_upright == 90 and views["rotation_to_upright_applied"] == 90
    for v in views["views"]:
        K = v["color_intrinsics"]
        assert (K["width"], K["height"]) == (480, 640)
        img = artefacts.read_image(out / v["color"])
        assert img.shape[:2] == (640, 480)
        depth = artefacts.read_exr(out / v["depth"])
        assert depth.shape == (v["depth_intrinsics"]["height"], v["depth_intrinsics"]["width"])
        valid = depth[depth > 0]
        assert 0.2 <= valid.min() and valid.max() <= 1.0
        p2 = np.array([p if p is not None else [np.nan] * 2 for p in v["landmarks"]["points2d"]])
        p3 = np.array([p if p is not None else [np.nan] * 3 for p in v["landmarks"]["points3d"]])
        ok = np.isfinite(p3).all(axis=1)
        assert ok.sum() > 200
        proj = np.stack([K["fx"] * p3[ok, 0] / p3[ok, 2] + K["cx"], K["fy"] * p3[ok, 1] / p3[ok, 2] + K["cy"]], axis=1)
        assert np.abs(proj - p2[ok]).max() < 1e-2
        assert len(v["multipie68"]["points2d"]) == 68


def test_landmark_stride_detects_only_around_the_candidates(video, video_views, ict_model_dir, run_cli):
    """landmark_stride: a coarse pass over every 3rd frame plans, only the frames near each
    group's candidates get landmarks, and the views are as good (here with 5 candidates a
    group, so that the 90 frames are long enough to gain)."""
    cap, truth, tmp = video
    out = tmp / "stride_views"
    settings = json.dumps({"landmark_stride": 3, "screening": {"keep_per_group": 5}})
    res = run_cli("select-frames", cap, "--out", out, "--model", ict_model_dir, "--settings-json", settings)
    assert res.exit_code == 0, res.output
    views = artefacts.read_json(out / "views.json", "hifihead.views/1")
    report = artefacts.read_json(out / "report.json", "hifihead.select-frames-report/1")
    assert views["groups_found"] == ["front", "left", "right", "up"]
    skipped = [f for f in report["frames"] if f["status"] == "skipped"]
    assert report["detector"]["stride"] == 3 and report["detector"]["frames_detected"] == 90 - len(skipped)
    assert 20 <= len(skipped) <= 60 and all(f["reasons"] == ["skipped"] and not f["face"] for f in skipped)
    T = _upright_truth(truth)
    front = views["views"][0]
    centre = T[front["frame"]][:3, 3]
    for v in views["views"][1:]:
        t = next(f for f in truth["frames"] if f["index"] == v["frame"])
        assert GROUPS[v["group"]].contains(t["yaw_deg"], t["pitch_deg"]) and not t["mouth_open"], v["group"]
        rot, at_face = _pose_errors(np.array(v["front_to_view"]).reshape(4, 4),
                                    T[v["frame"]] @ np.linalg.inv(T[front["frame"]]), centre)
        assert rot < 0.75 and at_face < 0.001, v["group"]    # every frame: <= 0.25 deg, 0.34 mm


def test_detection_runs_and_worker_chunks():
    from hifihead.frames.pipeline import _chunks, _runs
    assert _runs([0, 1, 2, 5, 6, 9]) == [[0, 1, 2], [5, 6], [9]]
    # video: the frames in order cut into equal pieces, a cut splitting a run
    assert _chunks([[0, 1, 2], [5, 6], [9]], 2, True) == [[[0, 1, 2]], [[5, 6], [9]]]
    assert _chunks([list(range(10))], 2, True) == [[[0, 1, 2, 3, 4]], [[5, 6, 7, 8, 9]]]
    assert _chunks([[0, 1, 2, 3]], 3, True) == [[[0]], [[1, 2]], [[3]]]
    assert _chunks([[0, 1, 2], [5]], 2, False) == [[[0], [2]], [[1], [5]]]     # stills: interleaved


def test_four_stills(video, ict_model_dir, run_cli):
    """Four stills (front, left, right, up), each its group's only candidate."""
    cap, truth, tmp = video
    frames = truth["frames"]
    sharp = [f for f in frames if not (f["blurred"] or f["eyes_closed"] or f["mouth_open"])]
    pick = {
        "front": min(sharp, key=lambda f: abs(f["yaw_deg"]) + abs(f["pitch_deg"])),
        "left": min(sharp, key=lambda f: abs(f["yaw_deg"] - 30) + abs(f["pitch_deg"])),
        "right": min(sharp, key=lambda f: abs(f["yaw_deg"] + 30) + abs(f["pitch_deg"])),
        "up": min(sharp, key=lambda f: abs(f["yaw_deg"]) + abs(f["pitch_deg"] - 22)),
    }
    order = ["up", "right", "front", "left"]          # any order
    stills = stills_capture(Capture(cap), [pick[g]["index"] for g in order], tmp / "stills")
    res = run_cli("select-frames", stills, "--out", tmp / "stills_views", "--model", ict_model_dir)
    assert res.exit_code == 0, res.output
    views = artefacts.read_json(tmp / "stills_views" / "views.json", "hifihead.views/1")
    assert sorted(views["groups_found"]) == ["front", "left", "right", "up"]
    for v in views["views"]:
        assert order[v["frame"]] == v["group"]
    T = _upright_truth(truth)
    front = next(v for v in views["views"] if v["group"] == "front")
    for v in views["views"]:
        gt = T[pick[v["group"]]["index"]] @ np.linalg.inv(T[pick["front"]["index"]])
        est = np.array(v["front_to_view"]).reshape(4, 4)
        rot, at_face = _pose_errors(est, gt, T[pick["front"]["index"]][:3, 3])
        assert rot < 1.2              # achieved: <= 0.46 deg, <= 0.44 mm at the face
        assert at_face < 0.0012
    assert front["relative_pose_method"] == "identity"
    assert all(v["depth_fusion"] is None for v in views["views"])   # stills: one frame each
    assert all(v["depth_blur_px"] == pytest.approx(0.983, abs=1e-3) for v in views["views"])   # still filtered


def test_single_front_still_reports_missing_groups(video, ict_model_dir, run_cli):
    cap, truth, tmp = video
    best = min((f for f in truth["frames"] if not (f["blurred"] or f["eyes_closed"])),
               key=lambda f: abs(f["yaw_deg"]) + abs(f["pitch_deg"]))
    stills = stills_capture(Capture(cap), [best["index"]], tmp / "one_still")
    res = run_cli("select-frames", stills, "--out", tmp / "one_views", "--model", ict_model_dir)
    assert res.exit_code == 0, res.output
    assert "missing left, right, up" in res.output
    views = artefacts.read_json(tmp / "one_views" / "views.json", "hifihead.views/1")
    assert views["groups_found"] == ["front"] and views["groups_missing"] == ["left", "right", "up"]
    assert set(views["missing_reasons"]) == {"left", "right", "up"}
    report = artefacts.read_json(tmp / "one_views" / "report.json", "hifihead.select-frames-report/1")
    assert report["groups"]["left"]["selected"] is None and report["groups"]["front"]["selected"] == 0


def test_real_portrait_landmarks_land_on_the_face(tmp_path, ict_model_dir, run_cli):
    """The real iPhone portrait selfie goes through as a still: front view, landmarks on the
    face (nose tip inside the face's depth silhouette, near the image centre; eyes above the
    mouth, the subject's right eye on the image left)."""
    src = shared("iphone-portrait-depth", "heic_face_data.heic")
    assert run_cli("ingest", src, "--out", tmp_path / "cap").exit_code == 0
    res = run_cli("select-frames", tmp_path / "cap", "--out", tmp_path / "views", "--model", ict_model_dir)
    assert res.exit_code == 0, res.output
    views = artefacts.read_json(tmp_path / "views" / "views.json", "hifihead.views/1")
    v = views["views"][0]
    assert v["group"] == "front" and views["mode"] == "stills"
    pts = np.array(v["landmarks"]["points2d"])
    K, dK = v["color_intrinsics"], v["depth_intrinsics"]
    depth = artefacts.read_exr(tmp_path / "views" / v["depth"])
    nose = pts[L.MP_NOSE_TIP]
    assert abs(nose[0] - K["width"] / 2) < 0.25 * K["width"] and abs(nose[1] - K["height"] / 2) < 0.25 * K["height"]
    u = int(round((nose[0] + 0.5) * dK["width"] / K["width"] - 0.5))
    w = int(round((nose[1] + 0.5) * dK["height"] / K["height"] - 0.5))
    z = depth[w, u]
    face = depth[(depth > 0) & (depth < z + 0.1)]
    assert 0.25 < z < 0.5 and face.size > 0.05 * depth.size   # on the near (face) blob, not the wall
    eyes = pts[L.MP_EYE["right"] + L.MP_EYE["left"]]
    mouth = pts[L.MP_LIPS]
    assert eyes[:, 1].max() < mouth[:, 1].min()
    assert pts[L.MP_EYE["right"], 0].mean() < nose[0] < pts[L.MP_EYE["left"], 0].mean()
    p3 = [p for p in v["landmarks"]["points3d"] if p is not None]
    assert len(p3) > 300 and 0.25 < np.median(np.array(p3)[:, 2]) < 0.5


def test_no_face_fails_cleanly(tmp_path, ict_model_dir, run_cli):
    cap = blank_capture(tmp_path / "blank", 12)
    res = run_cli("select-frames", cap, "--out", tmp_path / "views", "--model", ict_model_dir)
    assert res.exit_code == 2
    assert "no face found" in res.output and "12 frames" in res.output
    assert not (tmp_path / "views").exists()
    assert not any(p.name.startswith(".views") for p in tmp_path.iterdir())


def test_no_front_frame_fails_cleanly(video, ict_model_dir, run_cli):
    cap, truth, tmp = video
    side = [f["index"] for f in truth["frames"] if f["yaw_deg"] > 25][:3]
    stills = stills_capture(Capture(cap), side, tmp / "side_stills")
    out = tmp / "side_views"
    res = run_cli("select-frames", stills, "--out", out, "--model", ict_model_dir)
    assert res.exit_code == 2
    assert "no usable front frame" in res.output and "3 frames, 3 with a face" in res.output
    assert not out.exists()


def test_landmarks_from_a_file(video, video_views, ict_model_dir, run_cli):
    """The detector is replaceable: 68-point landmarks from a file give the same front frame."""
    cap, truth, tmp = video
    _, views, _ = video_views
    front = views["views"][0]
    pts68 = np.array(front["multipie68"]["points2d"])
    path = tmp / "landmarks.json"
    stills = stills_capture(Capture(cap), [front["frame"]], tmp / "file_still")   # its frame 0
    L.write_landmarks_file(path, L.MULTIPIE, {0: pts68}, source="test")
    res = run_cli("select-frames", stills, "--out", tmp / "file_views", "--model", ict_model_dir, "--landmarks", path)
    assert res.exit_code == 0, res.output
    v = artefacts.read_json(tmp / "file_views" / "views.json", "hifihead.views/1")
    assert v["landmark_scheme"] == "multipie68" and v["views"][0]["group"] == "front"
    assert abs(v["views"][0]["rough_pose"]["yaw_deg"] - front["rough_pose"]["yaw_deg"]) < 6


def test_settings_round_trip_and_config_defaults():
    """config.yaml's select_frames section and the schema's defaults equal the code's."""
    import yaml
    from pathlib import Path
    repo = Path(__file__).resolve().parents[1]
    cfg = yaml.safe_load((repo / "config.yaml").read_text())["select_frames"]
    assert Settings.from_mapping(cfg) == Settings()
    assert Settings.from_mapping(Settings().to_json()) == Settings()
    schema = json.loads((repo / "data_schema" / "config.schema.json").read_text())
    props = schema["properties"]["select_frames"]["properties"]
    for section in ("screening", "depth", "selection", "fusion"):
        defaults = {k: p["default"] for k, p in props[section]["properties"].items()}
        code = dataclasses.asdict(getattr(Settings(), section))
        assert {k: list(v) if isinstance(v, tuple) else v for k, v in code.items()} == defaults, section


def test_depth_preprocessing_never_crosses_the_silhouette():
    s = Depth()
    d = np.zeros((60, 60), np.float32)
    d[10:50, 10:40] = 0.45                     # the face
    d[30, 20] = 0                              # a hole inside: filled
    d[30, 10] = 0                              # a notch in the silhouette: not filled
    d[20:25, 40] = 0.9                         # flying pixels between face and background
    d[5, 5] = 1.5                              # the wall, beyond range
    out = preprocess(d, s)
    assert out[30, 20] == pytest.approx(0.45, abs=1e-3)
    assert out[30, 10] == 0 and out[30, 9] == 0 and out[5, 5] == 0
    assert (out[20:25, 40] == 0).all()
    assert (out[:, 41:] == 0).all() and (out[:10] == 0).all()
    assert fill_enclosed_holes(d, 0, 0.01) is d
    assert remove_flying_pixels(np.zeros((4, 4), np.float32), 0.02).max() == 0


def test_depth_preprocessing_of_a_box_equals_the_whole_maps():
    """``preprocess_box`` / ``preprocess_near`` (candidates preprocess only their landmarks' box) give
    the whole map's bytes: every step is local, and OpenCV's float bilateral filter does not
    depend on the crop's value range (a crop without the map's far wall or its holes)."""
    from hifihead.capture.camera import Intrinsics
    from hifihead.frames.depth import lift, preprocess_box, preprocess_near
    rng = np.random.default_rng(3)
    s = Depth()
    yy, xx = np.mgrid[:120, :100]
    d = (0.45 + 0.03 * np.cos(xx / 9.0) * np.sin(yy / 13.0) + rng.normal(0, 0.002, (120, 100))).astype(np.float32)
    d[(xx - 50) ** 2 / 40 ** 2 + (yy - 60) ** 2 / 55 ** 2 > 1] = 0         # the silhouette
    d[rng.random(d.shape) < 0.03] = 0                                       # holes, some filled
    d[:8, :30] = 0.95                                                       # a far wall in range
    d[60, 20:24] = 0.49                                                     # flying pixels
    whole = preprocess(d, s)
    for box in [(30, 40, 70, 90), (0, 0, 25, 20), (85, 100, 100, 120), (48, 58, 52, 62)]:
        part, (x0, y0) = preprocess_box(d, s, box)
        assert np.array_equal(part, whole[y0:y0 + part.shape[0], x0:x0 + part.shape[1]]), box
    K = Intrinsics(100, 120, 110.0, 110.0, 49.5, 59.5)
    pts = np.stack([rng.uniform(-5, 105, 300), rng.uniform(-5, 125, 300)], axis=1)   # some outside
    assert np.array_equal(lift(pts, preprocess_near(pts, d, s, K, K), K, K), lift(pts, whole, K, K), equal_nan=True)


def test_a_candidates_depth_rows_hold_its_box(tmp_path):
    """Candidates read only the stored depth rows behind their box (``stored_rows`` of the
    upright region, ``read_exr(rows=)``): the same pixels there, zeros elsewhere."""
    from hifihead.capture.camera import rotate_image, stored_rows
    rng = np.random.default_rng(4)
    a = rng.random((12, 9)).astype(np.float32)
    artefacts.write_exr(tmp_path / "d.exr", a, compression="rle")
    for rot in (0, 90, 180, 270):
        up = rotate_image(a, rot)
        for _ in range(10):
            x0, y0 = rng.integers(0, up.shape[1]), rng.integers(0, up.shape[0])
            x1, y1 = rng.integers(x0 + 1, up.shape[1] + 1), rng.integers(y0 + 1, up.shape[0] + 1)
            r0, r1 = stored_rows((x0, y0, x1, y1), rot, a.shape)
            part = artefacts.read_exr(tmp_path / "d.exr", (r0, r1))
            assert np.array_equal(rotate_image(part, rot)[y0:y1, x0:x1], up[y0:y1, x0:x1]), rot
            assert not part[:r0].any() and not part[r1:].any()


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(0)
    src = rng.normal(0, 0.05, (80, 3))
    a = np.radians(20)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.01, -0.02, 0.03])
    dst = src @ R.T + t + rng.normal(0, 0.0005, src.shape)
    dst[:20] += rng.normal(0, 0.03, (20, 3))   # a quarter moved non-rigidly
    fit = rigid.ransac_rigid(src, dst, 0.006, 200, 4, rng)
    assert fit.inliers[20:].mean() > 0.95 and fit.inliers[:20].mean() < 0.2
    assert rigid.rotation_angle_deg(fit.R @ R.T) < 0.2 and np.linalg.norm(fit.t - t) < 0.001
