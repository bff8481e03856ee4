"""refine/calibrate.py: the per-region band-energy calibration of the refined albedo."""

from __future__ import annotations

import numpy as np
import cv2

from hifihead.color import luminance
from hifihead.refine import calibrate
from hifihead.refine.augment import soft_regions

R = 1024


def _labels() -> np.ndarray:
    """Two regions (left / right half) inside a face square, 255 around it."""
    lab = np.full((R, R), 255, np.uint8)
    lab[64:-64, 64:R // 2] = 0
    lab[64:-64, R // 2:-64] = 1
    return lab


def _skin(rng, detail: float) -> np.ndarray:
    base = np.array([0.7, 0.5, 0.4], np.float32)
    pores = cv2.GaussianBlur(rng.standard_normal((R, R)).astype(np.float32), (0, 0), 0.8)
    return np.clip(base + detail * pores[..., None] * np.array([1, 0.7, 0.4], np.float32), 0, 1)


def test_fit_model_recovers_a_log_linear_relation():
    rng = np.random.default_rng(0)
    w = np.array([[0.5, -1.0, 2.0], [1.5, 0.2, -3.0]])        # 2 regions, 2 features + intercept
    feats, energies = [], []
    for _ in range(40):
        x = np.concatenate([rng.normal(size=(2, 2)), np.ones((2, 1))], 1)
        feats.append(x)
        energies.append(np.exp((x * w).sum(1) + rng.normal(scale=0.01, size=2)))
    cal = calibrate.fit_model(feats, energies, ridge=1e-6)
    assert np.allclose(cal.weights, w, atol=0.02)
    assert (cal.residual_std < 0.03).all()
    back = calibrate.Calibration.from_dict(cal.to_dict())
    assert np.allclose(back.predict(feats[0]), cal.predict(feats[0]), rtol=1e-4)


def test_apply_sets_each_regions_band_energy_and_leaves_the_rest():
    rng = np.random.default_rng(1)
    lab = _labels()
    inner = calibrate.inner_labels(lab, 2, calibrate.BAND_SIGMA * R / 1024)
    fit = _skin(rng, 0.002)
    refined = _skin(rng, 0.01)
    now = calibrate.band_energies(refined, inner, 2, R / 1024)
    target = np.array([4.0, 0.25]) * now                     # more detail on the left, less on the right
    # a calibration that predicts exactly these energies whatever the features: intercepts only
    weights = np.zeros((2, len(calibrate.FEATURE_SIGMAS) + 5))
    weights[:, -1] = np.log(target)
    cal = calibrate.Calibration(weights, np.zeros(2), target_scale=1.0)
    out, _, report = calibrate.apply(cal, fit, refined, lab, 1.0)
    got = calibrate.band_energies(out, inner, 2, R / 1024)
    assert np.allclose(got, target, rtol=0.15), (got, target)
    assert report["scales"][0] > 1.5 and report["scales"][1] < 0.7
    # the colour below the band is kept, and nothing changes off the regions
    low = lambda x: cv2.GaussianBlur(luminance(x).astype(np.float32), (0, 0), 6)
    inside = inner < 2
    assert np.abs(low(out) - low(refined))[inside].max() < 0.01
    far = cv2.dilate((lab != 255).astype(np.uint8), np.ones((9, 9), np.uint8)) == 0
    assert np.allclose(out[far], refined[far], atol=1e-6)


def test_solve_scales_stays_in_range_when_the_target_is_unreachable():
    rng = np.random.default_rng(2)
    lab = _labels()
    inner = calibrate.inner_labels(lab, 2, 1.0)
    x = _skin(rng, 0.01)
    high = x - cv2.GaussianBlur(x, (0, 0), 0.5)
    s = calibrate.solve_scales(x - high, high, inner, np.array([0.0, 1e9]), 0.25)
    assert 0 <= s[0] <= 1 and s[1] == calibrate.MAX_SCALE


def test_normal_detail_is_the_fits_band_scaled():
    rng = np.random.default_rng(3)
    n = np.dstack([0.05 * rng.standard_normal((64, 64)), 0.05 * rng.standard_normal((64, 64)), np.ones((64, 64))])
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    zero = calibrate.normal_detail(n, np.zeros((64, 64), np.float32), 1.0)
    one = calibrate.normal_detail(n, np.ones((64, 64), np.float32), 1.0)
    assert np.abs(zero).max() == 0 and np.abs(one[..., :2]).std() > 0.01
    assert np.allclose(calibrate.normal_detail(n, np.full((64, 64), 2, np.float32), 1.0), 2 * one, atol=1e-6)


def test_scale_map_is_the_soft_regions_weighting():
    lab = _labels()[::4, ::4].copy()
    values = np.array([2.0, 0.5])
    soft = soft_regions(lab, 2, 3.0)
    expect = np.tensordot(values.astype(np.float32), soft, 1) + (1 - soft.sum(0))
    assert np.allclose(calibrate.scale_map(values, lab, 3.0), expect, atol=1e-4)
