"""The optimize stage on a tiny synthetic capture rendered with known parameters."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from hifihead import artefacts
from hifihead.fitting import landmarks as LM
from hifihead.fitting import optimize as O
from hifihead.fitting import settings as S
from hifihead.render import deferred as D
from hifihead.synth.face_uv import face_triangles

SIZE = 200          # image side
F = 420.0           # focal length, px
CROP = 96


def _pose(yaw_deg: float, pitch_deg: float = 0.0, t=(0.0, 0.0, 0.5)) -> np.ndarray:
    """Model -> camera: model y up / z out of the face to OpenCV y down / z forward, turned."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ Ry @ Rx
    T[:3, 3] = t
    return T


def _texture(res: int = 64) -> np.ndarray:
    """(R, R, 3) smooth linear albedo with structure in u and v (photometric signal)."""
    c = (np.arange(res) + 0.5) / res
    u, v = np.meshgrid(c, c)
    base = np.array([0.55, 0.35, 0.25])
    mod = 0.15 * np.sin(6 * np.pi * u)[..., None] * np.array([1.0, 0.6, 0.3]) + 0.1 * np.cos(5 * np.pi * v)[..., None]
    return np.clip(base + mod, 0.02, 0.98).astype(np.float32)


def _perturb(T: np.ndarray, deg: float, mm: float, rng) -> np.ndarray:
    w = rng.normal(size=3)
    w *= np.radians(deg) / np.linalg.norm(w)
    R = O.rodrigues(torch.tensor(w[None], dtype=torch.float64))[0].numpy()
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    d = rng.normal(size=3)
    out[:3, 3] += d / np.linalg.norm(d) * mm * 1e-3
    return out


def make_scene(model, root: Path, groups=("front", "left", "right"), seed: int = 0, hole: bool = False,
               smile: float = 0.0, beard_mm: float = 0.0, depth_fn=None):
    """Write root/views (views.json + images) and root/init (fit-init.json + texture.exr) of a
    head with known identity; return (truth identity (K,), truth poses {group: (4, 4)}).
    Difficulties (the simulator's knobs): ``smile`` (mouthSmile weight of the rendered face),
    ``beard_mm`` (a dark volume in front of the chin), ``depth_fn(depth) -> depth``."""
    rng = np.random.default_rng(seed)
    K = model.identity.shape[0]
    c_true = np.zeros(K)
    c_true[:12] = rng.normal(0, 1.0, 12)
    V = model.shape(c_true)
    if smile > 0:
        names = model.expression_names
        V = V + smile * sum(model.expressions[names.index(n)] for n in ("mouthSmile_L", "mouthSmile_R"))
    beard = None
    if beard_mm > 0:
        from hifihead.geometry import vertex_normals
        from hifihead.synth.scene import add_beard, beard_weights
        beard = beard_weights(V, model.vertex_sets["landmarks68"], np.unique(np.asarray(model.triangles)[face_triangles(model)]))
        V = add_beard(V, vertex_normals(V, np.asarray(model.triangles)), beard, beard_mm * 1e-3)
    tris = np.asarray(model.triangles)[face_triangles(model)].astype(np.int64)
    tri_uv = np.asarray(model.uv, np.float32)[np.asarray(model.triangle_uv)[face_triangles(model)]]
    tex = _texture()
    table = LM.mediapipe_table()
    mp_tri = np.asarray(model.triangles)[[p["triangle"] for p in table["points"]]]
    mp_bary = np.array([p["bary"] for p in table["points"]])
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    yaw = {"front": 0.0, "left": 25.0, "right": -25.0, "up": 0.0}
    pitch = {"front": 0.0, "left": 0.0, "right": 0.0, "up": 15.0}
    K_json = {"width": SIZE, "height": SIZE, "fx": F, "fy": F, "cx": SIZE / 2 - 0.5, "cy": SIZE / 2 - 0.5}
    intr = torch.tensor([[F, F, SIZE / 2 - 0.5, SIZE / 2 - 0.5]])
    vdir, idir = root / "views", root / "init"
    views, poses_true, init_poses = [], {}, []
    sh = D.ambient_sh(1, level=1.0, dtype=torch.float64)
    sh[0, 1] = -0.25     # light from above (camera -y)
    sh[0, 2] = -0.2      # and from the camera
    for i, g in enumerate(groups):
        T = _pose(yaw[g], pitch[g])
        poses_true[g] = T
        Vc = V @ T[:3, :3].T + T[:3, 3]
        r = D.render(torch.tensor(Vc[None]), torch.tensor(tris), intr.double(), SIZE, SIZE,
                     texture=torch.tensor(tex.transpose(2, 0, 1)).double(), triangle_uv=torch.tensor(tri_uv).double(),
                     sh=sh)
        rgb = r.rgb[0].numpy()
        mask = r.mask[0].numpy()
        if beard is not None:       # hair colour where the rendered surface is beard
            vc, tt = torch.tensor(Vc[None]), torch.tensor(tris)
            fr = D.fragments(vc, tt, intr.double(), D.rasterize(vc, tris, intr.double(), SIZE, SIZE))
            cov = fr.scatter(D.interpolate_vertex(torch.tensor(beard[:, None]), tt, fr))[0, ..., 0].numpy()
            rgb = rgb * (1 - cov[..., None]) + np.array([0.05, 0.035, 0.025]) * cov[..., None]
        img = np.where(mask[..., None], rgb, 0.08)
        depth = r.depth[0].numpy().astype(np.float32)
        if depth_fn is not None:
            depth = depth_fn(depth).astype(np.float32)
        if hole and g == "front":
            depth[SIZE // 2 - 25: SIZE // 2 + 5, SIZE // 2 - 30: SIZE // 2 + 30] = 0.0   # a big hole
        from hifihead.color import srgb_encode
        (vdir / g).mkdir(parents=True)
        artefacts.write_image(vdir / g / "color.png", np.round(srgb_encode(img) * 255).astype(np.uint8))
        artefacts.write_exr(vdir / g / "depth.exr", depth)
        mp = np.einsum("lk,lkd->ld", mp_bary, Vc[mp_tri])
        mp2 = mp[:, :2] / mp[:, 2:] * F + SIZE / 2 - 0.5
        p68 = Vc[lm68]
        p68_2 = p68[:, :2] / p68[:, 2:] * F + SIZE / 2 - 0.5
        views.append({
            "group": g, "frame": i, "color": f"{g}/color.png", "depth": f"{g}/depth.exr",
            "color_intrinsics": K_json, "depth_intrinsics": K_json,
            "landmarks": {"scheme": "mediapipe478", "points2d": mp2.tolist(), "points3d": mp.tolist()},
            "multipie68": {"points2d": p68_2.tolist(), "points3d": p68.tolist()},
            "rough_pose": {"yaw_deg": yaw[g], "pitch_deg": pitch[g], "roll_deg": 0.0,
                           "model_to_camera": T.reshape(-1).tolist(), "residual_px": 0.0},
            "front_to_view": np.eye(4).reshape(-1).tolist(), "relative_pose_method": "identity",
            "blur_score": 1.0, "rigidity": None})
        init_poses.append({"group": g, "frame": i, "model_to_camera": _perturb(T, 1.0, 2.0, rng).reshape(-1).tolist(),
                           "rms_mm": 1.0})
    artefacts.write_json(vdir / "views.json", {
        "capture": "synthetic", "model": "ict", "mode": "stills", "rotation_to_upright_applied": 0,
        "groups_found": list(groups), "groups_missing": [], "landmark_scheme": "mediapipe478", "views": views},
        "hifihead.views/1")
    idir.mkdir(parents=True)
    artefacts.write_exr(idir / "texture.exr", tex)
    artefacts.write_json(idir / "fit-init.json", {
        "views": str(vdir), "model": "ict", "albedo_model": None,
        "shape": {"n_components": K, "identity": np.zeros(K).tolist(), "reg": 1.0},
        "albedo": None, "front": groups[0], "poses": init_poses,
        "texture": {"resolution": 64, "uv_tile": 0, "coverage": 1.0},
        "files": {"mesh": "mesh.ply", "texture": "texture.exr", "masks": {}}, "timings": {}},
        "hifihead.fit-init/1")
    return c_true, poses_true


def face_error_mm(model, identity, pose, c_true, pose_true) -> float:
    """Mean distance (mm) over face vertices between prediction and truth in the front camera."""
    v = np.unique(np.asarray(model.triangles)[face_triangles(model)])
    P = model.shape(identity)[v] @ pose[:3, :3].T + pose[:3, 3]
    G = model.shape(c_true)[v] @ pose_true[:3, :3].T + pose_true[:3, 3]
    return float(np.linalg.norm(P - G, axis=1).mean() * 1e3)


@pytest.fixture(scope="module")
def scene(ict_model, tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    c_true, poses = make_scene(ict_model, root)
    return root, c_true, poses


def _settings(**over) -> S.Settings:
    base = {"iterations": 25, "crop_size": CROP, "weights": {"identity": 0.0}, "refresh_every": 5,
            "albedo_resolution": 64, "report_identity": False}
    for k, v in over.items():
        if k == "weights":
            base["weights"].update(v)
        else:
            base[k] = v
    return S.make(base)


def _run(model, model_dir, root, out, **over):
    s = _settings(**over)
    return O.run(root / "views", root / "init", out, model_dir, None, s)


def _init_error(model, root, c_true, poses, group="front"):
    idoc = json.loads((root / "init" / "fit-init.json").read_text())
    T0 = np.asarray(next(p for p in idoc["poses"] if p["group"] == group)["model_to_camera"]).reshape(4, 4)
    return face_error_mm(model, np.zeros(len(c_true)), T0, c_true, poses[group])


def test_loss_decreases_and_geometry_beats_init(ict_model, ict_model_dir, scene, tmp_path):
    root, c_true, poses = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out")
    hist = json.loads((tmp_path / "out" / "losses.json").read_text())["history"]
    assert hist["total"][-1] < 0.5 * hist["total"][0]
    assert hist["depth"][-1] < hist["depth"][0]
    front = next(v for v in doc["views_used"] if v["group"] == "front")
    err = face_error_mm(ict_model, np.asarray(doc["shape"]["identity"]),
                        np.asarray(front["model_to_camera"]).reshape(4, 4), c_true, poses["front"])
    err0 = _init_error(ict_model, root, c_true, poses)
    assert err < 1.3, (err, err0)      # achieved 0.51 mm from 3.80 at fit-init
    # the written mesh is the fit in the front camera frame
    mesh = artefacts.read_ply(tmp_path / "out" / "mesh_front.ply")["vertices"]
    assert mesh.shape == (ict_model.n_vertices, 3)
    for g in ("front", "left", "right"):
        assert (tmp_path / "out" / "renders" / f"{g}.png").is_file()
        assert (tmp_path / "out" / "overlays" / f"{g}.png").is_file()
    assert (tmp_path / "out" / "losses.png").is_file()


@pytest.mark.parametrize("off", ["rgb", "depth", "landmarks"])
def test_each_loss_switches_off(ict_model, ict_model_dir, scene, tmp_path, off):
    root, c_true, poses = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out", iterations=3, weights={off: 0.0})
    hist = json.loads((tmp_path / "out" / "losses.json").read_text())["history"]
    assert doc["settings"]["weights"][off] == 0.0
    if off in ("rgb", "depth"):
        # a switched-off pixel term is not even evaluated during the loop (only for the
        # final report)
        assert all(x is None for x in hist[off][:-1])
        assert hist[off][-1] is not None
    # the remaining terms still drive the fit
    assert hist["total"][-1] < hist["total"][0]


def test_depth_only_fit_improves_geometry(ict_model, ict_model_dir, scene, tmp_path):
    root, c_true, poses = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out",
               weights={"rgb": 0.0, "landmarks": 0.0})
    front = next(v for v in doc["views_used"] if v["group"] == "front")
    err = face_error_mm(ict_model, np.asarray(doc["shape"]["identity"]),
                        np.asarray(front["model_to_camera"]).reshape(4, 4), c_true, poses["front"])
    assert err < 1.5, err              # achieved 0.61 mm from 3.80 at fit-init


def test_single_view_and_missing_groups(ict_model, ict_model_dir, scene, tmp_path):
    root, *_ = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out", iterations=2, views=["front", "up"])
    assert [v["group"] for v in doc["views_used"]] == ["front"]
    assert any("up" in n for n in doc["notes"])
    from hifihead.errors import InputError
    with pytest.raises(InputError):
        _run(ict_model, ict_model_dir, root, tmp_path / "none", iterations=1, views=["up"])


def test_holes_and_off_image_vertices_do_not_crash(ict_model, ict_model_dir, tmp_path):
    root = tmp_path / "scene"
    make_scene(ict_model, root, groups=("front", "left"), hole=True, seed=3)
    # a wrong-ish pose that pushes much of the head out of the crop and some vertices behind
    idoc = json.loads((root / "init" / "fit-init.json").read_text())
    T = np.asarray(idoc["poses"][1]["model_to_camera"]).reshape(4, 4)
    T[:3, 3] += [0.08, 0.0, -0.45]
    idoc["poses"][1]["model_to_camera"] = T.reshape(-1).tolist()
    artefacts.write_json(root / "init" / "fit-init.json", idoc, "hifihead.fit-init/1")
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out", iterations=3)
    assert np.isfinite(doc["shape"]["identity"]).all()
    assert all(np.isfinite(v["model_to_camera"]).all() for v in doc["views_used"])


def test_rasterize_survives_behind_camera_and_nan():
    v = np.array([[[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5], [0.0, 0.0, -0.2], [5.0, 5.0, 0.01],
                   [np.nan, 0, 1]]])
    tris = np.array([[0, 1, 2], [0, 1, 3], [0, 4, 2], [5, 1, 2]])
    tid = D.rasterize(v, tris, np.array([[100.0, 100.0, 50.0, 50.0]]), 100, 100)
    assert set(np.unique(tid)) <= {-1, 0, 2}
    assert (tid == 0).any()


def test_identity_term_with_a_registered_network(ict_model, ict_model_dir, scene, tmp_path):
    """The identity plumbing (composite, alignment, stale gradient) with a tiny stand-in
    network; the real SFace is exercised by scripts/bench_optimize.py."""
    from hifihead import identity

    class Tiny(identity.FeatureNetwork):
        name, input_size, dim = "tiny", 32, 16

        def __init__(self):
            g = torch.Generator().manual_seed(0)
            self.w = torch.randn(16, 3 * 8 * 8, generator=g)

        def embed(self, x):
            y = torch.nn.functional.adaptive_avg_pool2d(x, 8).flatten(1) @ self.w.T
            return torch.nn.functional.normalize(y, dim=1)

    identity.register_network("tiny-test", Tiny)
    root, *_ = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out", iterations=6, identity_every=3,
               identity_network="tiny-test", weights={"identity": 1.0})
    cos = doc["identity_cosine"]
    assert cos["init"] is not None and cos["final"] is not None and -1 <= cos["final"] <= 1
    hist = json.loads((tmp_path / "out" / "losses.json").read_text())["history"]["identity"]
    assert hist[0] is not None and hist[0] >= 0


def test_settings_overrides_and_errors():
    s = S.make({"iterations": 10}, S.parse_overrides(["weights.identity=0", "views=front,left", "iterations=50"]))
    assert s.iterations == 50 and s.weights.identity == 0.0 and s.views == ["front", "left"]
    with pytest.raises(ValueError):
        S.make({"nonsense": 1})
    with pytest.raises(ValueError):
        S.make(S.parse_overrides(["weights.rgb=abc"]))
    with pytest.raises(ValueError):
        S.make(S.parse_overrides(["weights.rgb=-1"]))


def test_cli_end_to_end(ict_model_dir, scene, tmp_path, run_cli):
    root, *_ = scene
    cfg = tmp_path / "config.yaml"
    cfg.write_text("optimize:\n  iterations: 2\n  crop_size: 64\n  albedo_resolution: 64\n")
    r = run_cli("optimize", root / "views", root / "init", "--out", tmp_path / "out", "--model", ict_model_dir,
                "--config", cfg, "--set", "weights.identity=0", "--set", "report_identity=false", "--quiet")
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(tmp_path / "out" / "optimize.json", "hifihead.optimize/1")
    assert doc["settings"]["iterations"] == 2 and doc["settings"]["crop_size"] == 64
    assert doc["reference"]["group"] == "front"
    assert json.loads((tmp_path / "out" / "mesh_front.json").read_text())["camera"] == "upright"
    # malformed input: one line, exit 2
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "views.json").write_text("{not json")
    r = run_cli("optimize", tmp_path / "bad", root / "init", "--out", tmp_path / "out2", "--model", ict_model_dir)
    assert r.exit_code == 2 and "views.json" in r.output
    r = run_cli("optimize", root / "views", root / "init", "--out", tmp_path / "out3", "--set", "weights.bogus=1")
    assert r.exit_code == 2
    # coefficients fitted in another basis are refused, not silently reinterpreted
    other = tmp_path / "init_other"
    shutil.copytree(root / "init", other)
    idoc = json.loads((other / "fit-init.json").read_text())
    idoc["shape"]["basis"] = "some-other-basis"
    artefacts.write_json(other / "fit-init.json", idoc, "hifihead.fit-init/1")
    r = run_cli("optimize", root / "views", other, "--out", tmp_path / "out4", "--model", ict_model_dir, "--quiet")
    assert r.exit_code == 2 and "some-other-basis" in r.output and not (tmp_path / "out4").exists()


def test_albedo_model_coefficients_are_fitted(ict_model, ict_model_dir, scene, tmp_path):
    """With an albedo package whose first mode is the scene's texture offset, the fit moves
    that coefficient towards its true value (1) from 0, and writes the fitted map."""
    from hifihead.albedo import model as albedo_model

    root, *_ = scene
    tex = _texture()
    grey = np.full_like(tex, 0.45)
    basis = np.stack([tex - grey, np.random.default_rng(1).normal(0, 0.02, tex.shape).astype(np.float32)])
    albedo_model.save(tmp_path / "albedo", grey, basis, np.array([1.0, 0.1]), {"dataset": "synthetic test", "n_maps": 3}, half=False)
    s = _settings(iterations=20, weights={"depth": 0.0, "landmarks": 0.0})
    doc = O.run(root / "views", root / "init", tmp_path / "out", ict_model_dir, tmp_path / "albedo", s)
    c = doc["albedo"]["coefficients"]
    assert len(c) == 2 and c[0] > 0.4, c
    assert artefacts.read_exr(tmp_path / "out" / "albedo.exr").shape == tex.shape


def test_config_yaml_optimize_section_matches_the_code_defaults():
    import yaml

    repo = Path(__file__).resolve().parents[1]
    cfg = dict(yaml.safe_load((repo / "config.yaml").read_text())["optimize"])
    cfg.pop("model")
    defaults = S.Settings().to_dict()

    def check(c, d, where=""):
        for k, v in c.items():
            if isinstance(v, dict) and k != "depth_clip_mm2":
                check(v, d[k], f"{where}{k}.")
            else:
                assert d[k] == v, f"{where}{k}: config.yaml {v!r} != code {d[k]!r}"

    check(cfg, defaults)
    assert S.make(cfg).to_dict() == defaults


# --- depth refinement (fitting.depth_refine) ---------------------------------------------------

def test_depth_refine_recovers_shape_and_pose_from_the_depth(ict_model, scene):
    """From the mean shape, placed 1 deg / 2 mm off (fit-init's perturbed front pose, the views'
    true relative poses: the refinement keeps those, Adam has aligned them), the Gauss-Newton
    fit to the views' depth alone gets the face within a fraction of a millimetre."""
    from hifihead.fitting import depth_refine
    root, c_true, poses = scene
    vdoc = json.loads((root / "views" / "views.json").read_text())
    idoc = json.loads((root / "init" / "fit-init.json").read_text())
    front0 = np.asarray(idoc["poses"][0]["model_to_camera"]).reshape(4, 4)
    T0 = np.stack([poses[g] @ np.linalg.inv(poses["front"]) @ front0 for g in ("front", "left", "right")])
    K = len(c_true)
    r = depth_refine.refine(ict_model, root / "views", vdoc["views"], T0, 0, np.zeros(K), S.Refine())
    err0 = _init_error(ict_model, root, c_true, poses)
    errs = [face_error_mm(ict_model, r.identity, r.poses[b], c_true, poses[g])
            for b, g in enumerate(("front", "left", "right"))]
    assert max(errs) < 0.15 * err0 and max(errs) < 0.5, (errs, err0)
    assert r.info["iterations"] >= 2 and r.info["mean_abs_mm_history"][-1] < r.info["mean_abs_mm_history"][0]
    # the views keep their relative poses: one rigid correction for all
    rel0 = T0[1] @ np.linalg.inv(T0[0])
    rel = r.poses[1] @ np.linalg.inv(r.poses[0])
    assert np.allclose(rel, rel0, atol=1e-9)


def _views_and_init_poses(scene):
    """The scene's views.json views, fit-init's poses (V, 4, 4), the truth's coefficients and
    poses, and the view groups."""
    root, c_true, poses = scene
    vdoc = json.loads((root / "views" / "views.json").read_text())
    idoc = json.loads((root / "init" / "fit-init.json").read_text())
    T0 = np.stack([np.asarray(p["model_to_camera"]).reshape(4, 4) for p in idoc["poses"]])
    return root, vdoc["views"], T0, c_true, poses, ("front", "left", "right")


def test_depth_refine_coarse_iterations_reach_the_same_fit(ict_model, scene):
    """Three Gauss-Newton steps on every 4th depth sample first (``coarse_iterations``), then
    all samples: the fit ends where the all-sample fit does (achieved 0.014 mm apart; errors
    0.157 / 0.165 mm against the truth)."""
    from hifihead.fitting import depth_refine
    root, views, T0, c_true, poses, groups = _views_and_init_poses(scene)
    K = len(c_true)
    fits = [depth_refine.refine(ict_model, root / "views", views, T0, 0, np.zeros(K),
                                S.Refine(views_move=True, coarse_iterations=ci, coarse_stride=4)) for ci in (0, 3)]
    err = [max(face_error_mm(ict_model, f.identity, f.poses[b], c_true, poses[g]) for b, g in enumerate(groups))
           for f in fits]
    apart = max(face_error_mm(ict_model, fits[1].identity, fits[1].poses[b], fits[0].identity, fits[0].poses[b])
                for b in range(len(groups)))
    assert err[1] < 1.1 * err[0] + 0.02 and apart < 0.04, (err, apart)


def test_depth_refine_moves_misaligned_views(ict_model, scene):
    """With fit-init's independently perturbed poses (1 deg, 2 mm each) the views' depth does
    not line up; views_move gives each non-front view its own rigid correction and recovers."""
    from hifihead.fitting import depth_refine
    root, views, T0, c_true, poses, groups = _views_and_init_poses(scene)
    K = len(c_true)
    fixed = depth_refine.refine(ict_model, root / "views", views, T0, 0, np.zeros(K), S.Refine())
    moved = depth_refine.refine(ict_model, root / "views", views, T0, 0, np.zeros(K),
                                S.Refine(views_move=True))
    err_fixed = max(face_error_mm(ict_model, fixed.identity, fixed.poses[b], c_true, poses[g]) for b, g in enumerate(groups))
    err_moved = max(face_error_mm(ict_model, moved.identity, moved.poses[b], c_true, poses[g]) for b, g in enumerate(groups))
    assert err_moved < 0.5 and err_moved < 0.25 * err_fixed, (err_moved, err_fixed)
    assert [m["group"] for m in moved.info["view_corrections"]] == ["left", "right"]
    assert all(m["deg"] > 0.3 for m in moved.info["view_corrections"])


def test_refine_runs_after_adam_and_switches_off(ict_model, ict_model_dir, scene, tmp_path):
    root, c_true, poses = scene
    on = _run(ict_model, ict_model_dir, root, tmp_path / "on")
    off = _run(ict_model, ict_model_dir, root, tmp_path / "off", refine={"iterations": 0})
    assert on["refine"]["iterations"] >= 1 and off["refine"] is None

    def err(doc):
        front = next(v for v in doc["views_used"] if v["group"] == "front")
        return face_error_mm(ict_model, np.asarray(doc["shape"]["identity"]),
                             np.asarray(front["model_to_camera"]).reshape(4, 4), c_true, poses["front"])
    assert err(on) < 0.7 * err(off), (err(on), err(off))
    # the final render/losses are of the refined fit: its depth residual is the smaller one
    assert on["final_losses"]["depth"] < off["final_losses"]["depth"]
    nodepth = _run(ict_model, ict_model_dir, root, tmp_path / "nd", iterations=2, weights={"depth": 0.0})
    assert nodepth["refine"] is None


def test_identity_loss_that_cannot_load_is_an_error(ict_model_dir, scene, tmp_path, run_cli):
    """Asked for the identity loss and its network cannot be loaded: exit 2 and nothing
    written, unless identity_optional says to go on without it (then optimize.json says so)."""
    root, *_ = scene
    common = [root / "views", root / "init", "--model", ict_model_dir, "--set", "iterations=1",
              "--set", "crop_size=64", "--set", "albedo_resolution=64", "--set", "refine.iterations=0",
              "--set", "identity_network=no-such-network", "--quiet"]
    r = run_cli("optimize", *common[:2], "--out", tmp_path / "a", *common[2:])
    assert r.exit_code == 2 and "no-such-network" in r.output and not (tmp_path / "a").exists()
    r = run_cli("optimize", *common[:2], "--out", tmp_path / "b", *common[2:], "--set", "identity_optional=true")
    assert r.exit_code == 0, r.output
    doc = artefacts.read_json(tmp_path / "b" / "optimize.json", "hifihead.optimize/1")
    assert any("identity loss off" in n for n in doc["notes"])


def test_real_sface_network_runs_inside_optimize(ict_model, ict_model_dir, scene, tmp_path):
    """The shipped SFace network (not a stand-in) through the identity term: features of input
    and render are compared and its gradient reaches the fit."""
    root, *_ = scene
    doc = _run(ict_model, ict_model_dir, root, tmp_path / "out", iterations=3, identity_every=1,
               identity_network="sface", weights={"identity": 1.0}, report_identity=True)
    assert not any("unavailable" in n for n in doc["notes"])
    cos = doc["identity_cosine"]
    assert cos["init"] is not None and cos["final"] is not None and -1 <= cos["final"] <= 1
    hist = json.loads((tmp_path / "out" / "losses.json").read_text())["history"]["identity"]
    assert all(h is not None and 0 <= h <= 4 for h in hist)
