"""The per-vertex refinement (fitting.vertex_refine): detail no basis spans is recovered from
the views' depth, noise is not amplified, and optimize writes the offset under the neutral."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hifihead import artefacts
from hifihead.fitting import quality as Q
from hifihead.fitting import settings as S
from hifihead.fitting import vertex_refine as VR
from hifihead.geometry import vertex_normals
from hifihead.register.surface import boundary_vertex_mask
from hifihead.render import deferred as D
from hifihead.synth.face_uv import face_triangles

from test_optimize import _pose, _run, make_scene

SIZE, F = 320, 700.0
GROUPS = {"front": (0.0, 0.0), "left": (30.0, 0.0), "right": (-30.0, 0.0), "up": (0.0, 15.0)}


def _bump(model, V: np.ndarray) -> np.ndarray:
    """(N,) a 1.5 mm Gaussian bump (sd 8 mm) on the left cheek: a detail no identity mode makes."""
    lm = np.asarray(model.vertex_sets["landmarks68"])
    centre = 0.5 * (V[lm[31]] + V[lm[2]]) + np.array([0.0, 0.0, 0.01])   # between nose wing and jaw
    centre = V[np.argmin(np.linalg.norm(V - centre, axis=1))]
    return 1.5e-3 * np.exp(-0.5 * (np.linalg.norm(V - centre, axis=1) / 8e-3) ** 2)


def _scene(model, root, c, displacement: np.ndarray | None, noise_mm: float = 0.0, seed: int = 0,
           blur_px: float = 0.0):
    """views/ with depth only of the face (shape c + displacement along the normals), blurred by a
    Gaussian of ``blur_px`` (recorded as views.json's depth_blur_px) when > 0; returns
    (views.json entries, poses (B, 4, 4), truth vertices (N, 3))."""
    rng = np.random.default_rng(seed)
    V = model.shape(c)
    if displacement is not None:
        V = V + displacement[:, None] * vertex_normals(V, np.asarray(model.triangles))
    tris = np.asarray(model.triangles)[face_triangles(model)].astype(np.int64)
    K_json = {"width": SIZE, "height": SIZE, "fx": F, "fy": F, "cx": SIZE / 2 - 0.5, "cy": SIZE / 2 - 0.5}
    intr = torch.tensor([[F, F, SIZE / 2 - 0.5, SIZE / 2 - 0.5]], dtype=torch.float64)
    views, poses = [], []
    for g, (yaw, pitch) in GROUPS.items():
        T = _pose(yaw, pitch, t=(0.0, 0.0, 0.4))
        r = D.render(torch.tensor((V @ T[:3, :3].T + T[:3, 3])[None]), torch.tensor(tris), intr, SIZE, SIZE)
        depth = r.depth[0].numpy()
        depth = np.where(depth > 0, depth + rng.normal(0, noise_mm * 1e-3, depth.shape), 0.0)
        if blur_px > 0:
            depth = Q.normalized_blur(depth, depth > 0, blur_px)
        (root / g).mkdir(parents=True)
        artefacts.write_exr(root / g / "depth.exr", depth.astype(np.float32))
        views.append({"group": g, "frame": 0, "depth": f"{g}/depth.exr", "color_intrinsics": K_json,
                      "depth_intrinsics": K_json, **({"depth_blur_px": blur_px} if blur_px > 0 else {})})
        poses.append(T)
    return views, np.stack(poses), V


def _coefficients(model) -> np.ndarray:
    c = np.zeros(model.identity.shape[0])
    c[:8] = np.random.default_rng(3).normal(0, 1.0, 8)
    return c


def _face_error_mm(model, V: np.ndarray, truth: np.ndarray) -> np.ndarray:
    fa = np.asarray(model.regions["face_A"]) > 0
    return 1e3 * np.linalg.norm(V[fa] - truth[fa], axis=1)


def test_a_detail_beyond_the_basis_is_recovered(ict_model, tmp_path):
    """The basis shape is exact except for a bump no mode spans: the refinement recovers most
    of the bump, leaves the rest of the face where it was, and the offset fades to zero."""
    c = _coefficients(ict_model)
    bump = _bump(ict_model, ict_model.shape(c))
    views, poses, truth = _scene(ict_model, tmp_path, c, bump)
    r = VR.refine(ict_model, tmp_path, views, poses, 0, c, [0.2] * 4, S.VertexRefine(), 0.4)
    base = ict_model.shape(c)
    err0 = _face_error_mm(ict_model, base, truth)
    err1 = _face_error_mm(ict_model, base + r.offset, truth)
    in_bump = bump[np.asarray(ict_model.regions["face_A"]) > 0] > 0.5e-3
    assert in_bump.sum() > 20
    # achieved (defaults): bump 0.906 -> 0.024 mm mean; elsewhere p90 0.005 mm
    assert err1[in_bump].mean() < 0.08 * err0[in_bump].mean(), (err1[in_bump].mean(), err0[in_bump].mean())
    assert np.percentile(err1[~in_bump], 90) < 0.02
    # same topology; zero outside the refined set; small at its border
    ids, skin = VR.refined_vertices(ict_model)
    outside = np.ones(ict_model.n_vertices, bool)
    outside[ids] = False
    assert r.offset.shape == (ict_model.n_vertices, 3) and not r.offset[outside].any()
    # the lid margins (where complete-head seats the eyeballs) are held
    margin = boundary_vertex_mask(skin, ict_model.n_vertices) & (np.asarray(ict_model.regions["eyes"]) > 0)
    assert margin.sum() > 10 and outside[margin].all()
    assert r.info["offset_mm"]["max_abs"] < 2.0
    assert r.info["mean_abs_mm_history"][-1] < 0.5 * r.info["mean_abs_mm_history"][0]


def test_noise_is_not_amplified(ict_model, tmp_path):
    """Depth noise of 0.3 mm on an exact basis shape: the offset stays far below the noise, and
    a view declared noisier (its estimated sigma) moves the face less."""
    c = _coefficients(ict_model)
    views, poses, truth = _scene(ict_model, tmp_path, c, None, noise_mm=0.3, seed=1)
    clean = VR.refine(ict_model, tmp_path, views, poses, 0, c, [0.3] * 4, S.VertexRefine(), 0.4)
    err = _face_error_mm(ict_model, ict_model.shape(c) + clean.offset, truth)
    # achieved (defaults): 0.017 mm mean, 0.035 p90 (the depth's own noise: 0.3 mm)
    assert err.mean() < 0.05 and np.percentile(err, 90) < 0.1, (err.mean(), np.percentile(err, 90))
    noisy = VR.refine(ict_model, tmp_path, views, poses, 0, c, [1.2] * 4, S.VertexRefine(), 0.4)
    assert noisy.info["view_weights"]["front"] == pytest.approx((0.4 / 1.2) ** 2)
    assert noisy.info["offset_mm"]["mean_abs"] < clean.info["offset_mm"]["mean_abs"]


def test_a_misplaced_view_is_corrected(ict_model, tmp_path):
    """The left view's pose off by 0.6 deg about the model origin and 0.5 mm (the size by which
    optimize's relative poses are off on the test heads): with the joint view corrections the
    refinement puts the view back and the face stays the (exact) basis shape; without them the
    misplaced depth bends the face."""
    from hifihead.register import rigid

    c = _coefficients(ict_model)
    views, poses, truth = _scene(ict_model, tmp_path, c, None)
    wrong = poses.copy()
    delta = np.eye(4)
    delta[:3, :3] = rigid.rodrigues(np.radians([0.2, 0.55, 0.1]))
    delta[:3, 3] = [0.4e-3, -0.3e-3, 0.1e-3]
    wrong[1] = poses[1] @ delta                 # about the model origin (inside the head)
    moved = VR.refine(ict_model, tmp_path, views, wrong, 0, c, [0.2] * 4, S.VertexRefine(), 0.4)
    fixed = VR.refine(ict_model, tmp_path, views, wrong, 0, c, [0.2] * 4, S.VertexRefine(move_views=False), 0.4)
    base = ict_model.shape(c)
    e_moved = _face_error_mm(ict_model, base + moved.offset, truth)
    e_fixed = _face_error_mm(ict_model, base + fixed.offset, truth)
    # achieved: 0.004 mm mean with the corrections, 0.114 without; the left view's correction
    # 0.594 deg against the 0.594 deg it was turned (the others < 0.001 deg)
    assert e_moved.mean() < 0.01 and e_fixed.mean() > 3 * e_moved.mean(), (e_moved.mean(), e_fixed.mean())
    corr = moved.info["view_corrections"]
    assert corr["left"]["rotation_deg"] == pytest.approx(rigid.rotation_angle_deg(delta), abs=0.05)
    assert corr["right"]["rotation_deg"] < 0.03 and corr["up"]["rotation_deg"] < 0.03
    assert fixed.info["view_corrections"] == {}


def test_optimize_writes_the_offset_under_the_neutral(ict_model, ict_model_dir, tmp_path, run_cli):
    root = tmp_path / "scene"
    make_scene(ict_model, root)
    on = _run(ict_model, ict_model_dir, root, tmp_path / "on", iterations=3)
    mesh = artefacts.read_ply(tmp_path / "on" / "mesh.ply")["vertices"].astype(np.float64)
    offset = np.load(tmp_path / "on" / on["files"]["identity_offset"])
    assert offset.shape == (ict_model.n_vertices, 3) and offset.dtype == np.float32 and np.abs(offset).max() > 0
    base = ict_model.shape(np.asarray(on["shape"]["identity"]))
    assert np.abs(mesh - (base + offset)).max() < 1e-6
    assert on["vertex_refine"]["vertices"] > 0 and on["timings"]["vertex_refine_s"] > 0
    off = _run(ict_model, ict_model_dir, root, tmp_path / "off", iterations=3, vertex_refine={"enabled": False})
    assert off["vertex_refine"] is None and off["files"]["identity_offset"] is None
    assert not (tmp_path / "off" / "identity_offset.npy").exists()
    nodepth = _run(ict_model, ict_model_dir, root, tmp_path / "nd", iterations=2, weights={"depth": 0.0})
    assert nodepth["vertex_refine"] is None and any("vertex refinement skipped" in n for n in nodepth["notes"])
    # the CLI switch
    res = run_cli("optimize", root / "views", root / "init", "--out", tmp_path / "cli", "--model", ict_model_dir,
                  "--no-vertex-refine", "--quiet", "--set", "iterations=1", "--set", "crop_size=64",
                  "--set", "weights.identity=0", "--set", "report_identity=false", "--set", "refine.iterations=0")
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "cli" / "optimize.json").read_text())["vertex_refine"] is None


def test_voxel_keys_group_points_as_their_cubes():
    """One integer per cube (fast to sort): the same cubes, first samples and counts as the
    (M, 3) integer rows, also when the cubes' range would overflow int64 (row fallback)."""
    from hifihead.fitting import depth_surface as DS

    rng = np.random.default_rng(0)
    for P, voxel in ((rng.normal(size=(5000, 3)) * 0.02, 1e-3), (np.array([[1e9, 0, 0], [-1e9, 0, 0], [1e9, 0, 0]]), 1e-6)):
        rows = np.floor(P / voxel).astype(np.int64)
        _, first, inv, n = np.unique(rows, axis=0, return_index=True, return_inverse=True, return_counts=True)
        _, first2, inv2, n2 = np.unique(DS.voxel_keys(P, voxel), return_index=True, return_inverse=True,
                                        return_counts=True)
        assert np.array_equal(np.sort(first), np.sort(first2))
        assert np.array_equal(n[inv.ravel()], n2[inv2])
        assert np.array_equal(DS.voxel_thin(P, voxel), np.sort(first))
    assert len(DS.voxel_keys(np.zeros((0, 3)), 1e-3)) == 0


def test_cleaner_depth_gets_a_lighter_prior(ict_model, tmp_path):
    """MAP: the prior was tuned on depth of ~0.3 mm estimated noise; views with half that noise
    (temporally fused) scale it by (0.15 / 0.3)^2, which follows the depth's detail closer
    without letting its noise through."""
    assert VR.prior_scale(np.array([0.15, 0.2, 0.1, 0.15]), 0.3) == pytest.approx(0.25)
    assert VR.prior_scale(np.array([0.5, 0.4]), 0.3) == 1.0 and VR.prior_scale(np.array([0.1]), 0.0) == 1.0
    c = _coefficients(ict_model)
    bump = _bump(ict_model, ict_model.shape(c))
    views, poses, truth = _scene(ict_model, tmp_path, c, bump, noise_mm=0.15, seed=2)
    base = ict_model.shape(c)
    in_bump = bump[np.asarray(ict_model.regions["face_A"]) > 0] > 0.5e-3
    errs = {}
    for name, s in (("scaled", S.VertexRefine()), ("tuned", S.VertexRefine(prior_noise_mm=0.0))):
        r = VR.refine(ict_model, tmp_path, views, poses, 0, c, [0.15] * 4, s, 0.4)
        errs[name] = _face_error_mm(ict_model, base + r.offset, truth)
        assert r.info["prior_scale"] == pytest.approx(0.25 if name == "scaled" else 1.0)
    # achieved: bump 0.014 mm mean (tuned prior 0.024); elsewhere p90 0.033 (0.019), the noise 0.15
    assert errs["scaled"][in_bump].mean() < 0.8 * errs["tuned"][in_bump].mean()
    assert np.percentile(errs["scaled"][~in_bump], 90) < 0.08


def test_the_depth_filter_blur_is_forward_modelled(ict_model, tmp_path):
    """Depth blurred by a 1 px Gaussian (select-frames' bilateral filter acts so on skin) rounds
    the nose, lips and the bump; with the blur the views record forward-modelled the refined face
    is closer to the truth than when the blurred depth is taken as it is."""
    from hifihead.frames.depth import filter_blur_px
    from hifihead.frames.settings import Depth

    # OpenCV's 5 px disc with spatial sigma 2 px has the second moment of a 0.98 px Gaussian
    assert filter_blur_px(Depth()) == pytest.approx(0.983, abs=0.002)
    assert filter_blur_px(Depth(bilateral_diameter=0)) == 0.0
    c = _coefficients(ict_model)
    bump = _bump(ict_model, ict_model.shape(c))
    views, poses, truth = _scene(ict_model, tmp_path, c, bump, blur_px=1.0)
    base = ict_model.shape(c)
    errs = {}
    for on in (True, False):
        r = VR.refine(ict_model, tmp_path, views, poses, 0, c, [0.2] * 4, S.VertexRefine(filter_blur=on), 0.4)
        errs[on] = _face_error_mm(ict_model, base + r.offset, truth)
        assert r.info["blur"][0] == ({"step_m": 0.0, "offset_m": 0.0, "blur_px": 1.0} if on else None)
    # achieved: 0.0074 mm mean with the forward model, 0.0355 without (p90 0.008 / 0.099)
    assert errs[True].mean() < 0.02 and errs[True].mean() < 0.5 * errs[False].mean(), \
        (errs[True].mean(), errs[False].mean())
