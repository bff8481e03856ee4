"""texture.detail: the capture's band in the albedo, the normal map cut to the fit's scale."""

from __future__ import annotations

import cv2
import numpy as np

from hifihead.color import srgb_decode, srgb_encode
from hifihead.texture import detail
from hifihead.texture.regions import OUTSIDE

H = 256
NAMES = ["cheeks", "lips"]
BAND = (4 / H, 8 / H)      # the library's 2-4 texels at 1024, here on a small map


def _labels() -> np.ndarray:
    lab = np.zeros((H, H), np.uint8)
    lab[:, H // 2:] = 1
    lab[:8] = OUTSIDE
    return lab


def _band(rng: np.random.Generator) -> np.ndarray:
    """A random pattern (H, H, 3) in the transfer's band (sRGB units)."""
    x = rng.standard_normal((H, H, 1)).astype(np.float32).repeat(3, -1)
    b = cv2.GaussianBlur(x, (0, 0), BAND[0] * H) - cv2.GaussianBlur(x, (0, 0), BAND[1] * H)
    return 0.04 * b / b.std()


def test_transfer_puts_the_captures_band_in_place_of_the_fits():
    rng = np.random.default_rng(0)
    base = np.full((H, H, 3), 0.6, np.float32)
    truth_band, other_band = _band(rng), _band(rng)
    truth = srgb_decode(np.clip(base + truth_band, 0, 1))
    fit = srgb_decode(np.clip(base + other_band, 0, 1))              # another head's detail
    # the capture: the truth's band at half the amplitude (blur), plus noise, at half resolution
    seen = srgb_decode(np.clip(base + 0.5 * truth_band + 0.01 * rng.standard_normal((H, H, 3)), 0, 1))
    delit = cv2.resize(seen, (H // 2, H // 2), interpolation=cv2.INTER_AREA)
    covered = np.ones((H // 2, H // 2), bool)
    out = detail.transfer(fit, delit, covered, _labels(), NAMES, gains={"cheeks": 2.0, "lips": 2.0}, keep={},
                          band=BAND)
    face = _labels() != OUTSIDE

    def err(x):
        return float(np.abs(srgb_encode(x) - srgb_encode(truth))[face].mean())

    # the band is part of the patterns' spectrum, so part of the error stays
    assert err(out) < 0.85 * err(fit)                               # achieved 0.64
    assert np.array_equal(out[~face], fit[~face])                   # off the charts: the fit


def test_transfer_with_nothing_to_do_is_the_fit():
    rng = np.random.default_rng(1)
    fit = srgb_decode(np.clip(0.5 + _band(rng), 0, 1))
    delit = np.zeros((H // 2, H // 2, 3), np.float32)
    same = detail.transfer(fit, delit, np.zeros((H // 2, H // 2), bool), _labels(), NAMES, share=0.0,
                           keep={"cheeks": 1.0, "lips": 1.0}, band=BAND)
    assert np.abs(same - fit).max() < 1e-5
    # unseen texels take the fit's own band: with keep 0 and gain 1 the fit comes back too
    back = detail.transfer(fit, delit, np.zeros((H // 2, H // 2), bool), _labels(), NAMES,
                           gains={"cheeks": 1.0, "lips": 1.0}, keep={}, band=BAND)
    assert np.abs(back - fit).max() < 1e-5


def test_smooth_normals_unit_and_closer_to_a_smooth_truth():
    rng = np.random.default_rng(2)
    truth = np.dstack([np.zeros((H, H, 2), np.float32), np.ones((H, H), np.float32)])
    noisy = truth + np.dstack([0.03 * rng.standard_normal((H, H, 2)).astype(np.float32), np.zeros((H, H), np.float32)])
    noisy /= np.linalg.norm(noisy, axis=-1, keepdims=True)
    smooth = detail.smooth_normals(noisy)
    assert np.allclose(np.linalg.norm(smooth, axis=-1), 1, atol=1e-5)

    def ang(n):
        return float(np.degrees(np.arccos(np.clip(n[..., 2], -1, 1))).mean())

    assert ang(smooth) < 0.6 * ang(noisy)                           # achieved 0.28
    assert np.array_equal(detail.smooth_normals(noisy, 0.0), noisy)
