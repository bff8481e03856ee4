"""Per-region band-energy calibration of the refined albedo's pore / hair band.

A network cannot place another head's pores from a 256 px fit, and L1 prefers their
conditional mean; the noise-drawn detail of the networks is of the right kind but not of the
right amount (too little where the truth is rich in detail, too much where it is smooth, and
the fit's own high band is other heads' detail at other places). So after the networks the
high band H = x - G(x, sigma) of the refined sRGB albedo x is rescaled per region of the
bases, ``x' = (x - H) + s(u, v) H``, with s the region's factor feathered across borders,
chosen so that the region's LoG band energy (sigma 1 texel at 1024, the detail metric's band)
equals a prediction of the truth's.

The prediction is a ridge regression of log(truth band energy) per region on features of the
fitted map alone (``features``: the log LoG energies of the fit at 1, 2 and 4 texels (4 at
1024 is one texel of the bases' 256: what the fit saw of the truth), its mean sRGB colour and
its lo-scale luminance contrast), learnt by ``train-refine`` on the same augmented,
regional-fitted training heads as the networks (``fit_model``). The model is a few numbers per
region, stored in refine.json (``calibration``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..color import luminance

BAND_SIGMA = 1.0          # LoG sigma (texels at 1024) whose energy is matched
FEATURE_SIGMAS = (1.0, 2.0, 4.0)
HIGH_PASS_SIGMA = 2.0     # the band that is rescaled: x - G(x, 2 texels at 1024)
MAX_SCALE = 8.0
RIDGE = 10.0              # on standardised features; tuning heads (seed 4343): 10 and 1e6 (intercept only) alike
# the energy aimed at, x the predicted (geometric-mean) truth energy. Drawn detail is not the
# truth's, so each unit of it costs its energy in MSE: on the tuning heads (seed 4343, 6 heads)
# 0.3 / 0.5 / 0.8 / 1.0 gave PSNR +0.10 / -0.18 / -0.58 / -0.82 dB against the fit and a median
# detail ratio of 0.56 / 0.93 / 1.49 / 1.87 (docs/refine.md)
TARGET_SCALE = 0.5
NORMAL_DETAIL = 0.5       # share of the fit's normal band put back under the calibrated albedo band
ENERGY_FLOOR = 1e-12


def log_band(y: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W) scale-normalised Laplacian of Gaussian of a luminance map (H, W) float32."""
    return cv2.Laplacian(cv2.GaussianBlur(y, (0, 0), sigma), cv2.CV_32F) * np.float32(sigma ** 2)


def inner_masks(labels: np.ndarray, n_regions: int, sigma: float) -> np.ndarray:
    """(K, H, W) bool: each region eroded by the LoG's reach (chart padding and borders are not detail)."""
    r = int(np.ceil(3 * sigma)) + 1
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return np.stack([cv2.erode((labels == i).astype(np.uint8), k) > 0 for i in range(n_regions)])


def features(srgb: np.ndarray, masks: np.ndarray, f: float) -> np.ndarray:
    """(K, F) features of a fitted sRGB albedo (H, W, 3) in each region mask (K, H, W) bool;
    f = resolution / 1024 (the texel scales are set at 1024)."""
    y = luminance(srgb).astype(np.float32)
    bands = [log_band(y, s * f) for s in FEATURE_SIGMAS]
    low = cv2.GaussianBlur(y, (0, 0), 4 * f)
    contrast = (y - low) ** 2
    rows = []
    for m in masks:
        if not m.any():
            rows.append(np.zeros(len(FEATURE_SIGMAS) + 5, np.float64))
            continue
        e = [np.log(float((b[m] ** 2).mean()) + ENERGY_FLOOR) for b in bands]
        rows.append(np.array([*e, *srgb[m].mean(0), np.log(float(contrast[m].mean()) + ENERGY_FLOOR), 1.0]))
    return np.asarray(rows)


def band_energies(srgb: np.ndarray, masks: np.ndarray, f: float) -> np.ndarray:
    """(K,) mean squared LoG band (sigma BAND_SIGMA x f) of the luminance in each region."""
    b = log_band(luminance(srgb).astype(np.float32), BAND_SIGMA * f)
    return np.array([float((b[m] ** 2).mean()) if m.any() else 0.0 for m in masks])


@dataclass(frozen=True)
class Calibration:
    """Per region k: log truth energy ~ features_k . weights[k] (ridge fit on training heads)."""
    weights: np.ndarray        # (K, F) float64
    residual_std: np.ndarray   # (K,) std of the training residuals of the log energy (nats)
    target_scale: float = TARGET_SCALE  # the energy aimed at = this x the predicted

    def to_dict(self) -> dict:
        return {"band_sigma": BAND_SIGMA, "high_pass_sigma": HIGH_PASS_SIGMA, "feature_sigmas": list(FEATURE_SIGMAS),
                "weights": self.weights.round(6).tolist(), "residual_std": self.residual_std.round(4).tolist(),
                "target_scale": self.target_scale}

    @staticmethod
    def from_dict(doc: dict) -> "Calibration":
        return Calibration(np.asarray(doc["weights"], np.float64), np.asarray(doc["residual_std"], np.float64),
                           float(doc.get("target_scale", 1.0)))

    def predict(self, feats: np.ndarray) -> np.ndarray:
        """(K,) predicted truth band energy per region from features (K, F)."""
        return np.exp((feats * self.weights).sum(1))


def fit_model(feats: list[np.ndarray], energies: list[np.ndarray], ridge: float = RIDGE,
              target_scale: float = TARGET_SCALE) -> Calibration:
    """Ridge regression per region of log(truth energy) on features, from training heads:
    feats[i] (K, F), energies[i] (K,) of head i. The intercept (last feature) is not shrunk."""
    X, E = np.stack(feats), np.stack(energies)          # (N, K, F), (N, K)
    k, nf = X.shape[1], X.shape[2]
    weights, spread = np.zeros((k, nf)), np.zeros(k)
    pen = ridge * np.eye(nf)
    pen[-1, -1] = 0.0
    for r in range(k):
        ok = E[:, r] > 0
        if ok.sum() < 2:
            continue
        x, t = X[ok, r], np.log(E[ok, r] + ENERGY_FLOOR)
        mu, sd = x[:, :-1].mean(0), x[:, :-1].std(0) + 1e-9
        xs = np.concatenate([(x[:, :-1] - mu) / sd, x[:, -1:]], 1)
        w = np.linalg.solve(xs.T @ xs + pen, xs.T @ t)
        # back to raw features: w_raw = w / sd, intercept absorbs the centring
        w_raw = np.concatenate([w[:-1] / sd, [w[-1] - float((w[:-1] * mu / sd).sum())]])
        weights[r] = w_raw
        spread[r] = float(np.std(t - x @ w_raw))
    return Calibration(weights, spread, target_scale)


def solve_scales(low: np.ndarray, high: np.ndarray, masks: np.ndarray, target: np.ndarray, f: float) -> np.ndarray:
    """(K,) factors s >= 0 with mean LoG energy of luminance(low + s high) = target per region
    (the energy is a quadratic in s; where the target is below its minimum, the minimiser)."""
    bl = log_band(luminance(low).astype(np.float32), BAND_SIGMA * f)
    bh = log_band(luminance(high).astype(np.float32), BAND_SIGMA * f)
    s = np.ones(len(masks))
    for k, m in enumerate(masks):
        if not m.any():
            continue
        a, b, c = float((bl[m] ** 2).mean()), float((bl[m] * bh[m]).mean()), float((bh[m] ** 2).mean())
        if c <= ENERGY_FLOOR:
            continue
        disc = b * b - c * (a - target[k])
        s[k] = (-b + np.sqrt(disc)) / c if disc > 0 else -b / c
    return np.clip(s, 0.0, MAX_SCALE)


def apply(calibration: Calibration, fit_srgb: np.ndarray, refined_srgb: np.ndarray, labels: np.ndarray,
          soft: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Calibrated refined sRGB albedo (H, W, 3), the normals' factor map (H, W) and a report.

    The normals' factor is the one that would give the FIT's own albedo band the target
    energy: the bases draw pores and hairs into albedo and normals with the same modes, so the
    fit's normal band scaled by it has the detail the albedo is given (``normal_detail``).

    fit_srgb: the regional fit (H, W, 3) sRGB, whose features predict the truth's energy;
    refined_srgb: the networks' output (H, W, 3) sRGB; labels (H, W) region index (other
    values: off the face); soft (K, H, W) feathered region weights (augment.soft_regions).
    """
    f = labels.shape[0] / 1024
    masks = inner_masks(labels, len(soft), BAND_SIGMA * f)
    target = calibration.target_scale * calibration.predict(features(fit_srgb, masks, f))
    x = np.asarray(refined_srgb, np.float32)
    high = x - cv2.GaussianBlur(x, (0, 0), HIGH_PASS_SIGMA * f)
    low = x - high
    s = solve_scales(low, high, masks, target, f)
    fit = np.asarray(fit_srgb, np.float32)
    fit_high = fit - cv2.GaussianBlur(fit, (0, 0), HIGH_PASS_SIGMA * f)
    s_fit = solve_scales(fit - fit_high, fit_high, masks, target, f)
    covered = soft.sum(0)
    as_map = lambda v: (np.tensordot(v.astype(np.float32), soft, 1) + (1 - covered)).astype(np.float32)
    out = np.clip(low + as_map(s)[..., None] * high, 0, 1)
    return out, as_map(s_fit), {"scales": s.round(3).tolist(), "fit_scales": s_fit.round(3).tolist(),
                                "target_energy": target.tolist()}


def normal_detail(fit_normal: np.ndarray, scale: np.ndarray, f: float) -> np.ndarray:
    """(H, W, 3) the fitted normal map's high band (n - G(n, HIGH_PASS_SIGMA x f)) x
    NORMAL_DETAIL x the normals' factor map of ``apply``, added to the normal net's output
    (which, trained with L1, flattens the band: docs/refine.md)."""
    n = np.asarray(fit_normal, np.float32)
    return (n - cv2.GaussianBlur(n, (0, 0), HIGH_PASS_SIGMA * f)) * (NORMAL_DETAIL * scale)[..., None]


def learn(store, regions: np.ndarray, face: np.ndarray, degrade, labels: np.ndarray, n_heads: int,
          rng: np.random.Generator, augment=None, ridge: float = RIDGE, target_scale: float = TARGET_SCALE,
          iterate=lambda xs: xs) -> Calibration:
    """The calibration of training data (``training_data.TrainingData``'s parts): every head of
    the store as it is, then augmented heads (``augment.augmented_head``) up to ``n_heads``,
    each degraded (regional-fitted) as for the networks; labels (R, R) region index per texel."""
    from ..color import srgb_encode
    from .augment import AugmentSettings, augmented_head

    f = labels.shape[0] / 1024
    masks = inner_masks(labels, len(regions), BAND_SIGMA * f)
    feats, energies = [], []
    for i in iterate(range(n_heads)):
        if i < len(store):
            true_a, true_n = (np.asarray(x, np.float32) for x in store.get(i))
        else:
            true_a, true_n, _ = augmented_head(store, regions, face, rng, augment or AugmentSettings())
        fit_a, _ = degrade(true_a, true_n, rng)
        feats.append(features(srgb_encode(fit_a).astype(np.float32), masks, f))
        energies.append(band_energies(srgb_encode(true_a).astype(np.float32), masks, f))
    return fit_model(feats, energies, ridge, target_scale)
