"""Scorers and registration: ICP recovers known poses, offsets score what they are, regions
partition the face, texture metrics behave, NICP registers a deformed copy, the CLI works."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from plyfile import PlyData

from hifihead.color import srgb_encode
from hifihead import artefacts, schemas
from hifihead.register import nicp, rigid
from hifihead.geometry import vertex_normals
from hifihead.register.surface import Surface, submesh
from hifihead.score import geometry, regions, texture


# --- fixtures -------------------------------------------------------------------------------

class Face:
    """A GT head from the ICT model (non-mean identity), its face region and landmarks."""

    def __init__(self, model):
        rng = np.random.default_rng(7)
        self.vertices = model.shape(rng.normal(scale=0.8, size=20))    # (N, 3) m, model frame
        self.triangles = model.triangles.astype(np.int64)
        # the skin surface only (no eyeballs, teeth, lashes): what a prediction looks like
        self.skin = self.triangles[model.triangle_part == model.part_names.index("face")]
        self.face = np.asarray(model.vertex_sets["face_narrow"])
        self.landmarks = self.vertices[model.vertex_sets["landmarks68"]]
        self.normals = vertex_normals(self.vertices, self.triangles)


@pytest.fixture(scope="module")
def face(ict_model):
    return Face(ict_model)


def rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    return rigid.rodrigues(np.radians(deg) * a / np.linalg.norm(a))


def pose(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


# head model -> OpenCV camera 40 cm away, face turned 10 degrees: model z (out of the face)
# looks back at the camera, model y (up) is camera -y
PLACE = pose(rot([0, 1, 0], 10) @ np.diag([1.0, -1.0, -1.0]), [0.01, -0.02, 0.40])


# --- (a) rigid perturbation -----------------------------------------------------------------

def test_icp_recovers_rigid_perturbation(face):
    """3 degrees + 5 mm off the known placement, 0.1 mm noise: before-ICP errors are large,
    after ICP they fall to the noise level and the perturbation is recovered."""
    pert = pose(rot([1, 2, 0.5], 3.0), [0.003, -0.003, 0.0025])          # |t| = 4.9 mm
    rng = np.random.default_rng(0)
    pred = rigid.apply(pert @ PLACE, face.vertices) + rng.normal(scale=1e-4, size=face.vertices.shape)
    r = geometry.score(pred, face.skin, face.vertices, face.triangles, face.face, face.landmarks, gt_to_pred=PLACE)
    before, after = r.report["results"]["before"], r.report["results"]["after"]
    print(f"before: {before['gt_to_pred']}\nafter: {after['gt_to_pred']}\npred->gt after: {after['pred_to_gt']}")
    assert before["gt_to_pred"]["median"] > 2.0
    assert after["gt_to_pred"]["median"] < 0.12 and after["gt_to_pred"]["p90"] < 0.3
    assert after["pred_to_gt"]["median"] < 0.12
    final = np.array(r.report["alignment"]["final_gt_to_pred"]).reshape(4, 4)
    assert r.report["alignment"]["icp_converged"]
    assert rigid.rotation_angle_deg(final @ np.linalg.inv(pert @ PLACE)) < 0.05
    moved = rigid.apply(final, face.vertices[face.face]) - rigid.apply(pert @ PLACE, face.vertices[face.face])
    assert np.sqrt((moved ** 2).sum(axis=1).mean()) < 1e-4                 # RMS < 0.1 mm
    assert r.report["alignment"]["correction_rotation_deg"] == pytest.approx(3.0, abs=0.1)
    for name in regions.NAMES:
        assert after["regions"][name]["gt_to_pred"]["median"] < 0.2


# --- (b) uniform offset ---------------------------------------------------------------------

def test_normal_offset_scores_its_size(face):
    """A surface 2 mm out along its normals scores 2 mm before ICP (tight). After ICP less:
    rigid ICP on a frontal patch absorbs much of a uniform offset by sliding the GT forward
    (measured: median ~0.5 mm, mean ~0.6 mm, the correction moving the face ~2.5 mm)."""
    pred = rigid.apply(PLACE, face.vertices + 0.002 * face.normals)
    r = geometry.score(pred, face.skin, face.vertices, face.triangles, face.face, face.landmarks, gt_to_pred=PLACE)
    before, after = r.report["results"]["before"], r.report["results"]["after"]
    print(f"before: {before['gt_to_pred']}\nafter: {after['gt_to_pred']}\n"
          f"correction {r.report['alignment']['correction_translation_mm']:.2f} mm")
    assert before["gt_to_pred"]["median"] == pytest.approx(2.0, abs=0.1)
    assert before["gt_to_pred"]["p90"] == pytest.approx(2.0, abs=0.1)
    assert before["pred_to_gt"]["median"] == pytest.approx(2.0, abs=0.1)
    assert after["gt_to_pred"]["median"] < before["gt_to_pred"]["median"]
    assert 0.1 < after["gt_to_pred"]["mean"] < 2.0


def test_similarity_mode_handles_scale(face):
    """A prediction 8 % too large scores ~0 mm in similarity mode, with or without landmarks."""
    s = pose(1.08 * np.eye(3), [0, 0, 0])
    pert = pose(rot([0, 1, 0.3], 2.0), [0.002, 0.001, -0.002])
    pred = rigid.apply(pert @ PLACE @ s, face.vertices)
    rigid_only = geometry.score(pred, face.skin, face.vertices, face.triangles, face.face, face.landmarks, gt_to_pred=PLACE)
    assert rigid_only.report["results"]["after"]["gt_to_pred"]["median"] > 1.0
    for lm in (None, rigid.apply(pert @ PLACE @ s, face.landmarks)):
        r = geometry.score(pred, face.skin, face.vertices, face.triangles, face.face, face.landmarks,
                           gt_to_pred=PLACE, similarity=True, pred_landmarks=lm)
        assert r.report["alignment"]["scale"] == pytest.approx(1.08, abs=1e-3)
        assert r.report["results"]["after"]["gt_to_pred"]["median"] < 0.02
        assert r.report["alignment"]["used_pred_landmarks"] == (lm is not None)


def test_surface_distance_is_point_to_triangle():
    """A point above the middle of a big triangle is at its height, not at a corner's distance."""
    s = Surface(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    c = s.closest(np.array([[0.25, 0.25, 0.003], [2.0, 0.0, 0.0]]))
    assert c.distance[0] == pytest.approx(0.003, abs=1e-7)
    assert c.distance[1] == pytest.approx(1.0, abs=1e-6) and c.on_boundary[1] and not c.on_boundary[0]


# --- (c) regions ------------------------------------------------------------------------------

def test_regions_partition_the_face(face, ict_model):
    pts = face.vertices[face.face]
    label = regions.label(pts, face.landmarks)
    counts = np.bincount(label, minlength=len(regions.NAMES))
    print(dict(zip(regions.NAMES, counts.tolist())))
    assert label.min() >= 0 and label.max() < len(regions.NAMES) and counts.sum() == len(pts)
    assert (counts > 100).all(), "every region is non-empty"
    where = {v: k for k, v in enumerate(face.face)}
    lm_idx = ict_model.vertex_sets["landmarks68"]
    name = lambda i: regions.NAMES[label[where[lm_idx[i]]]]   # noqa: E731
    assert name(30) == "nose" and name(33) == "nose"
    assert name(48) == "mouth" and name(62) == "mouth"
    assert name(37) == "eyes" and name(19) == "eyes"
    assert name(8) == "jaw" and name(4) == "jaw"
    top = pts[:, 1].argmax()
    assert regions.NAMES[label[top]] == "forehead"
    # the midpoint of outer eye corner and mouth corner is cheek
    cheek = 0.5 * (face.landmarks[36] + face.landmarks[48])
    assert regions.NAMES[label[np.linalg.norm(pts - cheek, axis=1).argmin()]] == "cheeks"
    # the face-aligned frame makes the labels independent of the GT's frame
    moved = rigid.apply(PLACE, pts)
    assert (regions.label(moved, rigid.apply(PLACE, face.landmarks)) == label).all()


# --- (d) texture ------------------------------------------------------------------------------

def _albedo(h=96, w=96, seed=0) -> np.ndarray:
    """A smooth skin-like linear RGB map (h, w, 3) with fine detail."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([0.45 + 0.15 * np.sin(3 * x), 0.30 + 0.1 * np.cos(2 * y), 0.22 + 0.05 * x * y], axis=-1)
    detail = 0.03 * np.sin(40 * x + 25 * y)[..., None] + 0.01 * rng.normal(size=(h, w, 1))
    return np.clip(base + detail, 0.01, 0.95)


def test_texture_metrics():
    gt = _albedo()
    mask = np.zeros(gt.shape[:2], bool)
    mask[8:-8, 10:-6] = True
    same, _ = texture.score(gt.copy(), gt, mask)
    assert same["normalised"]["psnr_db"] is None                      # infinite
    assert same["normalised"]["ssim"] == pytest.approx(1.0, abs=1e-9)
    assert same["normalised"]["ciede2000"]["mean"] == pytest.approx(0.0, abs=1e-9)

    dark, _ = texture.score(0.8 * gt, gt, mask)
    assert dark["normalisation"]["gains_rgb"] == pytest.approx([1.25] * 3, rel=1e-9)
    assert dark["raw"]["psnr_db"] < 30
    assert dark["normalised"]["psnr_db"] is None or dark["normalised"]["psnr_db"] > 80
    assert dark["normalised"]["ssim"] == pytest.approx(1.0, abs=1e-6)
    assert dark["raw"]["ciede2000"]["mean"] > 3

    noisy = gt + np.random.default_rng(1).normal(scale=0.02, size=gt.shape)
    bad, de = texture.score(noisy, gt, mask)
    print(f"0.8x raw PSNR {dark['raw']['psnr_db']:.1f} dB; noise 0.02: PSNR {bad['normalised']['psnr_db']:.1f} dB, "
          f"SSIM {bad['normalised']['ssim']:.3f}, dE00 {bad['normalised']['ciede2000']['mean']:.2f}")
    assert 20 < bad["normalised"]["psnr_db"] < 40
    assert bad["normalised"]["ssim"] < 0.95
    assert bad["normalised"]["ciede2000"]["mean"] > 0.5
    assert (de[~mask] == 0).all() and (de[mask] > 0).mean() > 0.9

    # what lies outside the mask does not matter, even under the SSIM windows at its edge
    garbage = gt.copy()
    garbage[~mask] = np.random.default_rng(2).random(((~mask).sum(), 3))
    again, _ = texture.score(garbage, gt, mask)
    assert again["normalised"]["psnr_db"] is None and again["normalised"]["ssim"] == pytest.approx(1.0, abs=1e-9)


def test_ciede2000_reference_pairs():
    """Sharma, Wu & Dalal (2005) test data, pairs 1, 2, 3, 7, 17, 19."""
    a = np.array([[50, 2.6772, -79.7751], [50, 3.1571, -77.2803], [50, 2.8361, -74.0200],
                  [50, 0, 0], [50, 2.5, 0], [50, 2.5, 0]])
    b = np.array([[50, 0, -82.7485], [50, 0, -82.7485], [50, 0, -82.7485],
                  [50, -1, 2], [73, 25, -18], [50, 3.1736, 0.5854]])
    expected = [2.0425, 2.8615, 3.4412, 2.3669, 27.1492, 1.0000]
    assert texture.ciede2000(a, b) == pytest.approx(expected, abs=1e-4)
    assert texture.ciede2000(b, a) == pytest.approx(expected, abs=1e-4)


# --- (e) NICP ---------------------------------------------------------------------------------

def _sphere_cap(subdivisions=3, radius=0.08):
    m = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(subdivisions)
    v = np.asarray(m.vertices)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    idx, tri = submesh(np.asarray(m.triangles), v[:, 2] > -0.2, len(v))   # open: has a boundary
    return v[idx] * radius, tri


def _other_topology(vertices, triangles):
    """The same surface with a different triangulation (each triangle split in four)."""
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    m = m.subdivide_midpoint(1)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def test_nicp_registers_deformed_copy():
    """A sphere cap, sheared/stretched, bent and moved, remeshed: NICP from 10 landmarks
    brings the template onto it (sub-0.1 mm residuals both ways); without the bend (an affine
    deformation) it also finds the true correspondence."""
    tv, tt = _sphere_cap()
    affine = np.array([[1.08, 0.05, 0.0], [0.0, 0.95, 0.03], [0.0, 0.0, 1.0]])
    move = pose(1.05 * rot([0.3, 1, 0.2], 8), [0.01, -0.02, 0.3])
    lm = np.random.default_rng(0).choice(len(tv), 10, replace=False)
    for bend in (0.0, 1.0):
        deformed = tv @ affine.T
        deformed[:, 2] += bend * tv[:, 0] ** 2                      # up to 6 mm, not affine
        deformed = rigid.apply(move, deformed)
        target, target_tri = _other_topology(deformed, tt)
        r = nicp.nicp(tv, tt, target, target_tri, template_landmarks=lm, target_landmarks=deformed[lm])
        fwd, back = r.residuals["registered_to_target"], r.residuals["target_to_registered"]
        corr = np.linalg.norm(r.vertices - deformed, axis=1) * 1e3
        start = np.linalg.norm(rigid.apply(r.initial, tv) - deformed, axis=1) * 1e3
        print(f"bend {bend}: start {np.median(start):.2f} mm, residual fwd p90 {fwd['p90']:.4f} back p90 "
              f"{back['p90']:.4f} mm, true-correspondence median {np.median(corr):.3f} mm")
        assert fwd["p90"] < 0.1 and back["p90"] < 0.5 and back["n_far"] == 0
        if bend == 0:
            assert np.median(start) > 3 and np.percentile(corr, 90) < 0.05


# --- (f) CLI ----------------------------------------------------------------------------------

def _write_truth(tmp_path, face, albedo: np.ndarray | None = None):
    """A truth folder per the capture-truth schema: the GT skin mesh and two frames."""
    truth = tmp_path / "truth"
    truth.mkdir()
    artefacts.write_ply(truth / "mesh.ply", face.vertices, face.skin)
    (truth / "face_vertices.json").write_text(json.dumps(face.face.tolist()))
    second = PLACE @ pose(rot([0, 1, 0], 5), [0.0, 0.0, 0.0])      # the head turned 5 more degrees
    frames = [{"index": i, "timestamp": 0.1 * i, "model_to_camera": m.ravel().tolist(), "yaw_deg": 0.0,
               "pitch_deg": 0.0, "roll_deg": 0.0, "blurred": False, "eyes_closed": False, "mouth_open": False}
              for i, m in enumerate([PLACE, second])]
    obj = {"capture": "../capture", "head": {"kind": "population", "source": "test"}, "mesh": "mesh.ply",
           "landmarks68": face.landmarks.tolist(), "face_vertices": "face_vertices.json", "albedo": None,
           "intrinsics": {"width": 480, "height": 640, "fx": 500.0, "fy": 500.0, "cx": 240.0, "cy": 320.0},
           "rotation_to_upright": 0, "frames": frames}
    if albedo is not None:
        artefacts.write_exr(truth / "albedo.exr", albedo.astype(np.float32))
        obj["albedo"] = "albedo.exr"
    artefacts.write_json(truth / "truth.json", obj, "hifihead.capture-truth/1")
    return truth, second


def test_cli_geometry_end_to_end(tmp_path, face, run_cli):
    truth, second = _write_truth(tmp_path, face)
    # the prediction is in frame 1's camera, named by its sidecar
    pred = tmp_path / "pred.ply"
    artefacts.write_ply(pred, rigid.apply(second, face.vertices), face.skin)
    (tmp_path / "pred.json").write_text(json.dumps({"reference_frame": 1}))
    out = tmp_path / "score"
    r = run_cli("score", "geometry", pred, "--truth", truth, "--out", out)
    assert r.exit_code == 0, r.output
    report = json.loads((out / "geometry-score.json").read_text())
    schemas.validate_format(report, "hifihead.geometry-score/1")
    assert report["inputs"]["frame"] == 1
    assert report["results"]["before"]["gt_to_pred"]["max"] < 0.01       # exact placement
    ply = PlyData.read(str(out / "error_map.ply"))
    assert len(ply["vertex"]) == report["n_gt_face_vertices"] == len(face.face)
    assert {"error_mm", "error_before_mm", "region", "red"} <= set(ply["vertex"].data.dtype.names)
    assert artefacts.read_image(out / "error_map.png").shape[2] == 3

    # --frame overrides the sidecar: frame 0's placement is 5 degrees off, which ICP corrects
    r = run_cli("score", "geometry", pred, "--truth", truth, "--frame", "0", "--out", out)
    assert r.exit_code == 0, r.output
    report = json.loads((out / "geometry-score.json").read_text())
    assert report["results"]["before"]["gt_to_pred"]["median"] > 1.5
    assert report["results"]["after"]["gt_to_pred"]["median"] < 0.01
    assert report["alignment"]["correction_rotation_deg"] == pytest.approx(5, abs=0.01)

    # the generic form
    (tmp_path / "lm.json").write_text(json.dumps(face.landmarks.tolist()))
    (tmp_path / "t.json").write_text(json.dumps(second.tolist()))
    r = run_cli("score", "geometry", pred, "--gt", truth / "mesh.ply", "--gt-face-vertices", truth / "face_vertices.json",
                "--gt-landmarks", tmp_path / "lm.json", "--gt-to-pred", tmp_path / "t.json", "--out", tmp_path / "g")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "g" / "geometry-score.json").read_text())
    assert report["results"]["before"]["gt_to_pred"]["max"] < 0.01


def test_cli_texture_end_to_end(tmp_path, face, run_cli):
    gt = _albedo(128, 128)
    truth, _ = _write_truth(tmp_path, face, albedo=gt)
    pred = tmp_path / "pred.png"                                  # 8-bit sRGB, half resolution, darker
    small = texture.fit_to(0.7 * gt, (64, 64))
    artefacts.write_image(pred, (srgb_encode(small) * 255 + 0.5).astype(np.uint8))
    mask = np.zeros((128, 128), np.uint8)
    mask[20:110, 16:100] = 255
    artefacts.write_image(tmp_path / "mask.png", mask)
    out = tmp_path / "tex"
    r = run_cli("score", "texture", pred, "--truth", truth, "--mask", tmp_path / "mask.png", "--out", out)
    assert r.exit_code == 0, r.output
    report = json.loads((out / "texture-score.json").read_text())
    schemas.validate_format(report, "hifihead.texture-score/1")
    assert report["prediction_resized"] and report["n_pixels"] == 90 * 84
    assert report["normalised"]["psnr_db"] > report["raw"]["psnr_db"] + 5
    assert report["normalised"]["ssim"] > 0.8
    assert artefacts.read_image(out / "delta_e.png").shape == (128, 128, 3)
    # no mask: where both maps have content (here everywhere)
    r = run_cli("score", "texture", pred, "--gt", truth / "albedo.exr", "--out", out)
    assert r.exit_code == 0, r.output
    assert json.loads((out / "texture-score.json").read_text())["mask_fraction"] == 1.0


def test_cli_bad_inputs_name_the_file(tmp_path, face, run_cli):
    truth, _ = _write_truth(tmp_path, face)
    missing = tmp_path / "nope.ply"
    r = run_cli("score", "geometry", missing, "--truth", truth, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "nope.ply" in r.output and "not found" in r.output
    cloud = tmp_path / "cloud.ply"
    artefacts.write_ply(cloud, face.vertices[:100])
    r = run_cli("score", "geometry", cloud, "--truth", truth, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "cloud.ply" in r.output and "no faces" in r.output
    pred = tmp_path / "pred.ply"
    artefacts.write_ply(pred, face.vertices, face.skin)
    r = run_cli("score", "geometry", pred, "--truth", tmp_path / "elsewhere", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "truth.json" in r.output
    r = run_cli("score", "geometry", pred, "--truth", truth, "--frame", "7", "--out", tmp_path / "o")
    assert r.exit_code == 2 and "no frame with index 7" in r.output
    r = run_cli("score", "texture", tmp_path / "tex.png", "--truth", truth, "--out", tmp_path / "o")
    assert r.exit_code == 2 and "truth.json" in r.output and "no albedo" in r.output
    assert not (tmp_path / "o").exists()
