"""Robustness of optimize on what real captures bring (issue 15): the depth-quality estimate and
its MAP weighting, facial hair, single views, and the ground-truth-free quality measures; each
simulator difficulty (Portrait-style depth, a beard, a slight smile) keeps the fit within 1.3x
of its clean-capture error."""

from __future__ import annotations

import json
from functools import partial

import cv2
import numpy as np
import pytest

from hifihead.fitting import crops as C
from hifihead.fitting import quality as Q
from hifihead.synth.sensor import portrait_depth

from test_optimize import _init_error, _run, face_error_mm, make_scene


def _slanted_face_depth(n: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) depth in metres: a slanted, gently curved surface at ~0.45 m, and its mask."""
    v, u = np.mgrid[0:n, 0:n] / n
    z = 0.45 + 0.02 * u + 0.01 * v - 0.015 * ((u - 0.5) ** 2 + (v - 0.5) ** 2)
    return z, np.ones((n, n), bool)


def test_depth_noise_and_quantisation_are_estimated_from_the_depth():
    z, m = _slanted_face_depth()
    rng = np.random.default_rng(0)
    for sigma_mm in (0.3, 1.0):
        q = Q.depth_quality(z + rng.normal(0, sigma_mm * 1e-3, z.shape), m)
        assert q.step_mm == 0.0
        assert abs(q.noise_mm - sigma_mm) < 0.2 * sigma_mm, q       # achieved within ~5 %
    raw = np.round(z / 1.1e-3) * 1.1e-3                           # Portrait-style terraces
    q = Q.depth_quality(raw, m)
    assert q.zero_step_fraction > 0.5 and abs(q.step_mm - 1.1) < 0.15, q
    assert q.sigma_mm >= 1.1 / np.sqrt(12) * 0.9
    # clean depth keeps its weight; white noise beyond the reference counts as reference^2 / noise^2
    def dq(noise, step=0.0, corr=1.0):
        return Q.DepthQuality(noise, step, 0.0, float(np.hypot(noise, step / np.sqrt(12))), 1000, corr)
    assert Q.depth_weight(dq(0.2), 0.35) == 1.0
    assert Q.depth_weight(dq(0.7), 0.35) == pytest.approx(0.25)
    assert Q.depth_weight(dq(float("nan")), 0.35) == 1.0


def test_a_face_shapes_own_coherence_is_no_terrace():
    """Broad camera-facing parts put many pixels at a few depths, so a low-noise (e.g. temporally
    fused) surface coheres at some q on its own; only the excess over its smoothed self counts."""
    n = 200
    v, u = np.mgrid[0:n, 0:n] / n
    rng = np.random.default_rng(3)
    for a in (0.02, 0.04):
        z = 0.45 + a * np.maximum((u - 0.5) ** 2 + (v - 0.5) ** 2 - 0.04, 0) + rng.normal(0, 1e-4, (n, n))
        zmm, ok = z * 1e3, np.ones((n, n), bool)
        assert Q.terrace_step(zmm.ravel()) > 0                       # the values alone: a false step
        assert Q.terrace_step(zmm.ravel(), Q.smoothed(zmm, ok).ravel()) == 0.0
        assert Q.depth_quality(z, ok, focal_px=420.0).step_mm == 0.0


def test_terrace_step_follows_the_complex_coherence_definition():
    """The float32 cos / sin coherence decides as |mean exp(2 pi i z / q)| in complex128 does."""
    q = np.arange(0.3, 2.0 + 1e-9, 0.02)

    def reference(z, smooth):
        def r(x):
            return np.abs(np.exp(2j * np.pi * (x[None] - x.mean()) / q[:, None]).mean(axis=1))
        peak = r(z) - r(smooth) > 5.0 / np.sqrt(len(z))
        return float(q[np.flatnonzero(peak)[-1]]) if peak.any() else 0.0

    rng = np.random.default_rng(5)
    v, u = np.mgrid[0:150, 0:150] / 150
    found = 0
    for step in (0.4, 0.9, 1.1, 1.7):
        z = 450 + 60 * u + 20 * (v - 0.5) ** 2 + rng.normal(0, 0.1, u.shape)
        for zz in (z, cv2.GaussianBlur(np.round(z / step) * step, (0, 0), 1.0)):
            smooth = Q.smoothed(zz, np.ones(zz.shape, bool))
            got = Q.terrace_step(zz.ravel(), smooth.ravel())
            assert got == reference(zz.ravel(), smooth.ravel())
            found += got > 0
    assert found >= 3                                              # the terraced maps are found


def test_smoothed_terraces_are_found_and_their_pixels_count_as_fewer_samples():
    z, m = _slanted_face_depth(200)
    z = 0.45 + 4 * (z - 0.45)                                      # ~ face-like depth range (60 mm)
    rng = np.random.default_rng(2)
    q = Q.depth_quality(portrait_depth(z.astype(np.float32), 1.1e-3, 1.0), m, focal_px=420.0)
    assert q.zero_step_fraction < 0.3 and abs(q.step_mm - 1.1) < 0.12, q      # smoothed: no zero steps; achieved 1.16
    assert q.terrace_mm > 0 and q.correlation_px >= 1.0
    for clean in (z, z + rng.normal(0, 0.3e-3, z.shape)):          # smooth or noisy, not quantised
        assert Q.depth_quality(clean, m, focal_px=420.0).step_mm == 0.0
    # quantisation adds step^2 / 12 per sample, counted once per correlated pixel: 1.2 mm terraces
    # shared by 3 pixels weigh as noise of sqrt(0.4^2 + 0.36) = 0.72 mm against a 0.4 mm reference
    w = Q.depth_weight(Q.DepthQuality(0.3, 1.2, 0.0, 0.47, 1000, 3.0), 0.4)
    assert w == pytest.approx(0.16 / (0.16 + 3 * 1.44 / 12))
    assert Q.correlation_area(rng.normal(size=(80, 80)), np.ones((80, 80), bool)) == pytest.approx(1.0, abs=0.1)
    smooth = cv2.GaussianBlur(rng.normal(size=(80, 80)), (0, 0), 1.0)
    assert Q.correlation_area(smooth, np.ones((80, 80), bool)) > 4.0       # a 1-px blur shares errors: ~5.6


def _bumpy_face_depth(n: int = 200) -> np.ndarray:
    """(n, n) metres: the slanted surface of ``_slanted_face_depth`` scaled to a face's depth
    range, with a nose-like bump (curvature the blur rounds)."""
    z, _ = _slanted_face_depth(n)
    v, u = np.mgrid[0:n, 0:n] / n
    return (0.45 + 4 * (z - 0.45) - 0.02 * np.exp(-((u - 0.5) ** 2 + (v - 0.5) ** 2) / 0.02)).astype(np.float32)


def test_the_blur_after_quantisation_is_found_from_the_terraces():
    z = _bumpy_face_depth()
    m = np.ones(z.shape, bool)
    raw = portrait_depth(z, 1.1e-3, 0.0) * 1e3
    for sigma in (0.5, 1.0, 1.5):
        d = portrait_depth(z, 1.1e-3, sigma) * 1e3
        q, o = Q.terrace_grid(d[m], 1.15)                        # a step 4.5 % off is refined
        assert abs(q - 1.1) < 0.01 and np.abs(Q.quantise(raw, q, o) - raw).max() < 0.1, (q, o)   # the grid
        est = Q.terrace_blur_px(d, m, m, q, o)
        assert abs(est - sigma) < 0.1 * sigma, (sigma, est)      # achieved within 2 %
    assert Q.terrace_blur_px(raw, m, m, *Q.terrace_grid(raw[m], 1.1)) < 0.3


def test_the_blur_offset_undoes_what_the_filter_did_to_the_models_depth():
    from hifihead.fitting.terrace_blur import Terraces, blur_offset
    z = _bumpy_face_depth().astype(np.float64)
    blurred = portrait_depth(z.astype(np.float32), 1e-7, 1.0).astype(np.float64)       # no terraces
    d = portrait_depth(z.astype(np.float32), 1.1e-3, 1.0).astype(np.float64)
    t = Terraces(1.1e-3, 0.0, 1.0)
    inner = np.zeros(z.shape, bool)
    inner[10:-10, 10:-10] = True

    def err_mm(x):
        return 1e3 * float(np.abs(x - z)[inner].mean())

    # with the model at the truth the forward model undoes the filter: the blur's (achieved
    # 0.0054 -> 0.00003 mm), and on terraces the quantisation's too (0.059 -> 0.0001 mm)
    assert err_mm(blurred + blur_offset(blurred, z, t, quantised=False)) < 0.05 * err_mm(blurred)
    assert err_mm(d + blur_offset(d, z, t, quantised=True)) < 0.05 * err_mm(d)
    assert not blur_offset(d, np.zeros_like(z), t, quantised=True).any()        # where no model is drawn


def test_geman_mcclure_weights_stop_outliers_pulling():
    from hifihead.fitting.surface_fit import geman_mcclure
    r = np.array([0.0, 1.0, 8.0])
    w = geman_mcclure(r, 1.0)
    assert w[0] == 1.0 and w[1] == pytest.approx(0.25) and r[2] * w[2] < 0.02      # L1 would pull with 1


def test_outer_bound_lets_hair_stand_in_front_of_the_skin_but_not_the_model():
    """A flat patch whose target carries a 3 mm bump of 'hair' (the patch's one mode): two-sided
    pairs follow the hair, one-sided ones (the target an outer bound) leave the skin flat, and
    from a start in front of the hair they pull the model back behind it."""
    from hifihead.fitting import surface_fit as SF
    from hifihead.geometry import vertex_normals
    from hifihead.register.surface import Surface
    n = 25
    gx, gy = np.meshgrid(np.linspace(-0.03, 0.03, n), np.linspace(-0.03, 0.03, n))
    V = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], 1)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.concatenate([np.stack([i, i + 1, i + n + 1], 1), np.stack([i, i + n + 1, i + n], 1)])   # normals +z
    r = np.hypot(V[:, 0], V[:, 1])
    basis = np.zeros((1, n * n, 3))
    basis[0, :, 2] = 1e-3 * np.exp(-0.5 * (r / 0.008) ** 2)         # 1 mm bump per unit
    H = V + 3.0 * basis[0]
    target = SF.Target(H, vertex_normals(H, F), [Surface(H, F)])
    for c0 in (0.0, 5.0):
        def fit(bound):
            return SF.fit(V, basis, F, target, np.eye(4), np.array([c0]), iterations=15, l1_delta_m=5e-4,
                          sigma_m=3e-3, outer_bound=bound).coefficients[0]
        assert fit(None) > 1.5                          # follows the hair: achieved 2.11
        assert abs(fit(r < 0.02)) < 0.1, c0             # the skin: achieved 0.02 from both starts


def test_hair_vertices_are_the_ones_under_the_mask_grown_in_model_space():
    from hifihead.fitting.depth_refine import hair_vertices
    x = np.linspace(-0.05, 0.05, 11)
    V = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)     # a row of vertices facing +z
    N = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = 0.5                                                 # camera 0.5 m in front
    intr = np.array([[100.0, 100.0, 10.0, 10.0]])
    mask = np.zeros((21, 21), bool)
    mask[:, 10] = True                                            # the column of x = 0
    hit = hair_vertices(V, N, T[None], intr, [mask], 0.0)
    assert np.flatnonzero(hit).tolist() == [5]
    assert np.flatnonzero(hair_vertices(V, N, T[None], intr, [mask], 0.011)).tolist() == [4, 5, 6]
    assert not hair_vertices(V, -N, T[None], intr, [mask], 0.011).any()         # facing away: not seen


def test_smile_score_measures_the_smile_weight_against_the_identitys_own_mouth(ict_model):
    from hifihead.fitting.optimize import smile_score
    from hifihead.fitting.settings import Settings
    lm = np.asarray(ict_model.vertex_sets["landmarks68"])
    names = ict_model.expression_names
    K = ict_model.identity.shape[0]
    threshold = Settings().absorb_smile_weight

    def image(V):                                                 # frontal view: y down
        return V[lm, :2] * np.array([1.0, -1.0])

    smile = sum(ict_model.expressions[names.index(n)] for n in ("mouthSmile_L", "mouthSmile_R"))
    rng = np.random.default_rng(3)
    for c in [np.zeros(K)] + [rng.normal(0, 1, K) for _ in range(3)]:
        V = ict_model.shape(c)
        neutral, smiling = smile_score(image(V), ict_model, c), smile_score(image(V + 0.3 * smile), ict_model, c)
        assert abs(neutral) < 0.05 and abs(smiling - 0.3) < 0.05, (neutral, smiling)      # achieved 0.000 / 0.300
        # both sides of the gate with margin (neutral captures measure <= 0.13 from fit-init's shape)
        assert neutral < 0.5 * threshold and smiling > 1.25 * threshold


def test_landmark_error_and_coefficient_stats():
    det = np.zeros((1, 68, 2))
    det[0, :, 0] = np.arange(68)
    det[0, 36], det[0, 45] = [0, 0], [50, 0]                     # eye distance 50 crop px
    proj = det.copy()
    proj[0, 27:, 1] += 2.0                                       # inner points 2 px off, jaw far off
    proj[0, :17] += 40.0
    e = Q.landmark_error(proj, det, np.ones((1, 68), bool), np.array([3.0]))
    assert e["px"] == pytest.approx(6.0) and e["iod_pct"] == pytest.approx(4.0)
    s = Q.coefficient_stats(np.array([3.0, -4.0, 0.5]))
    assert s["norm_sd"] == pytest.approx(np.sqrt(25.25)) and s["max_abs_sd"] == 4.0 and s["beyond_limit"] == 1


@pytest.fixture(scope="module")
def scenes(ict_model, tmp_path_factory):
    """Three-view clean scene and the same head with each difficulty."""
    out = {}
    for name, kw in {"clean": {}, "portrait": {"depth_fn": partial(portrait_depth, step_m=1.1e-3, smooth_px=1.0)},
                     "beard": {"beard_mm": 8.0}, "smile": {"smile": 0.3}}.items():
        root = tmp_path_factory.mktemp(name)
        c_true, poses = make_scene(ict_model, root, **kw)
        out[name] = root, c_true, poses
    return out


def _error(model, doc, c_true, poses) -> float:
    front = next(v for v in doc["views_used"] if v["group"] == "front")
    return face_error_mm(model, np.asarray(doc["shape"]["identity"]), np.asarray(front["model_to_camera"]).reshape(4, 4),
                         c_true, poses["front"])


def test_facial_hair_mask_finds_the_beard(scenes):
    crops = {}
    for name in ("clean", "beard"):
        root = scenes[name][0]
        v = json.loads((root / "views" / "views.json").read_text())["views"][0]
        crops[name] = C.load_view(root / "views", v, np.eye(4), size=96, hair=True)
    # same head, pose and crop box: the beard is where the two images differ
    truth = (np.abs(crops["beard"].srgb - crops["clean"].srgb).max(-1) > 0.15) & crops["beard"].face_mask
    found = crops["beard"].hair_mask
    recall = (found & truth).sum() / truth.sum()
    precision = (found & truth).sum() / max(found.sum(), 1)
    assert recall > 0.5 and precision > 0.6, (recall, precision)     # achieved 0.75 / 0.78
    assert np.nonzero(found)[0].min() > crops["beard"].mp[2, 1]      # nothing above the nose base


@pytest.fixture(scope="module")
def errors(ict_model, ict_model_dir, scenes, tmp_path_factory):
    out = {}
    for name, (root, c_true, poses) in scenes.items():
        doc = _run(ict_model, ict_model_dir, root, tmp_path_factory.mktemp(f"fit-{name}"))
        out[name] = _error(ict_model, doc, c_true, poses), doc
    return out


# Measured on this 96-px scene (mm, front-camera face error; scripts/eval_robust_knobs.py), with
# the geometry-first schedule: clean 0.16, smile 0.18 (1.13x), Portrait-style depth 0.17 (1.08x;
# 0.47 = 2.9x before the terraces' blur and quantisation were forward-modelled in the depth
# refinement), beard 0.039 (0.24x: one-sided depth pairs near the hair, two rounds; 0.67 with the
# joint schedule it took before, 1.68 geometry first without the one-sided band). With the joint
# schedule alone: clean 0.52, smile 0.44, portrait 0.58.


@pytest.mark.parametrize("knob", ["portrait", "beard", "smile"])
def test_each_difficulty_keeps_the_fit_within_1_3x_of_clean(ict_model, scenes, errors, knob):
    clean, _ = errors["clean"]
    err, doc = errors[knob]
    init = _init_error(ict_model, scenes[knob][0], scenes[knob][1], scenes[knob][2])
    assert err <= 1.3 * clean, (knob, err, clean, init)
    if knob == "beard":
        assert any(d["facial_hair_pixels"] > 0 for d in doc["quality"]["depth"])
        assert doc["refine"]["hair_vertices_excluded"] > 0 and doc["refine"]["hair_vertices_bounded"] > 0
        assert doc["refine"]["rounds"] == 2 and not any("joint Adam schedule" in n for n in doc["notes"])
    if knob == "smile":       # the landmarks showed the smile: expressions absorbed it, not the identity
        assert doc["settings"]["expressions"] and min(doc["views_used"][0]["expressions"][e]
                                                      for e in ("mouthSmile_L", "mouthSmile_R")) > 0.15
    else:
        assert doc["settings"]["expressions"] == []


@pytest.mark.parametrize("knob,bound", [("clean", 1.0), ("portrait", 0.45), ("beard", 0.1), ("smile", 0.9)])
def test_each_difficulty_stays_near_its_measured_error(errors, knob, bound):
    """Regression guard at ~2x of what is achieved (see above)."""
    assert errors[knob][0] < bound, errors[knob][0]


def test_quality_block_and_depth_weights(errors):
    _, doc = errors["clean"]
    q = doc["quality"]
    assert [d["group"] for d in q["depth"]] == ["front", "left", "right"]
    assert all(d["depth_weight"] == 1.0 for d in q["depth"])           # noise-free renders
    assert q["identity"]["norm_sd"] > 0 and q["identity_fit_init"]["norm_sd"] == 0.0
    _, doc = errors["portrait"]
    assert all(d["sigma_mm"] > 0.1 for d in doc["quality"]["depth"])
    # terraced depth: a step, correlated errors and the lower weight, all found from the depth
    assert all(d["step_mm"] > 0.9 and d["correlation_px"] > 2.0 and d["depth_weight"] < 0.5
               for d in doc["quality"]["depth"])                   # achieved 1.10-1.12, 2.7-3.0, 0.34-0.37
    # the refinement found the terraces' grid and blur (the simulator's 1.1 mm, 1 px) in every view
    views = doc["refine"]["terrace_blur"]["views"]
    assert all(abs(t["step_m"] - 1.1e-3) < 0.03e-3 and abs(t["blur_px"] - 1.0) < 0.15 for t in views), views
    assert "terrace_blur" not in errors["clean"][1]["refine"]


def test_one_noisy_view_cannot_bend_the_face(ict_model, ict_model_dir, tmp_path):
    rng = np.random.default_rng(1)
    c_true, poses = make_scene(ict_model, tmp_path / "noisy", groups=("front",),
                               depth_fn=lambda d: np.where(d > 0, d + rng.normal(0, 2e-3, d.shape), 0))
    doc = _run(ict_model, ict_model_dir, tmp_path / "noisy", tmp_path / "out")
    assert any(n.startswith("one view: expressions") for n in doc["notes"])
    assert doc["settings"]["expressions"] == ["jawOpen", "mouthSmile_L", "mouthSmile_R"]
    q = doc["quality"]
    assert q["depth"][0]["sigma_mm"] > 1.0 and q["depth"][0]["depth_weight"] < 0.4
    assert q["identity"]["max_abs_sd"] < 3.0
    err = _error(ict_model, doc, c_true, poses)
    assert err < _init_error(ict_model, tmp_path / "noisy", c_true, poses), err
