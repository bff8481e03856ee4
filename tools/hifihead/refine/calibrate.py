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


def inner_labels(labels: np.ndarray, n_regions: int, sigma: float) -> np.ndarray:
    """(H, W) int: each texel's region where the region, eroded by the LoG's reach, holds it
    (chart padding and borders are not detail), else n_regions."""
    r = int(np.ceil(3 * sigma)) + 1
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    out = np.full(labels.shape, n_regions, np.int64)
    for i in range(n_regions):
        out[cv2.erode((labels == i).astype(np.uint8), k) > 0] = i
    return out


def _region_means(x: np.ndarray, inner: np.ndarray, n_regions: int) -> np.ndarray:
    """(K,) mean of x (H, W) over each region of an ``inner_labels`` map (0 where empty)."""
    count = np.bincount(inner.ravel(), minlength=n_regions + 1)[:n_regions]
    total = np.bincount(inner.ravel(), weights=x.ravel().astype(np.float64), minlength=n_regions + 1)[:n_regions]
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def features(srgb: np.ndarray, inner: np.ndarray, n_regions: int, f: float) -> np.ndarray:
    """(K, F) features of a fitted sRGB albedo (H, W, 3) per region of ``inner`` (inner_labels);
    f = resolution / 1024 (the texel scales are set at 1024). Empty regions get zeros."""
    y = luminance(srgb).astype(np.float32)
    energies = [_region_means(log_band(y, s * f) ** 2, inner, n_regions) for s in FEATURE_SIGMAS]
    contrast = _region_means((y - cv2.GaussianBlur(y, (0, 0), 4 * f)) ** 2, inner, n_regions)
    colour = np.stack([_region_means(srgb[..., c], inner, n_regions) for c in range(3)], 1)
    present = np.bincount(inner.ravel(), minlength=n_regions + 1)[:n_regions] > 0
    rows = np.concatenate([np.log(np.stack(energies, 1) + ENERGY_FLOOR), colour,
                           np.log(contrast + ENERGY_FLOOR)[:, None], np.ones((n_regions, 1))], 1)
    return np.where(present[:, None], rows, 0.0)


def band_energies(srgb: np.ndarray, inner: np.ndarray, n_regions: int, f: float) -> np.ndarray:
    """(K,) mean squared LoG band (sigma BAND_SIGMA x f) of the luminance in each region."""
    return _region_means(log_band(luminance(srgb).astype(np.float32), BAND_SIGMA * f) ** 2, inner, n_regions)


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


def solve_scales(low: np.ndarray, high: np.ndarray, inner: np.ndarray, target: np.ndarray, f: float) -> np.ndarray:
    """(K,) factors s >= 0 with mean LoG energy of luminance(low + s high) = target per region
    of ``inner`` (the energy is a quadratic in s; where the target is below its minimum, the minimiser)."""
    k = len(target)
    bl = log_band(luminance(low).astype(np.float32), BAND_SIGMA * f)
    bh = log_band(luminance(high).astype(np.float32), BAND_SIGMA * f)
    a, b, c = (_region_means(x, inner, k) for x in (bl * bl, bl * bh, bh * bh))
    ok = c > ENERGY_FLOOR
    c = np.where(ok, c, 1.0)
    disc = b * b - c * (a - target)
    s = np.where(disc > 0, (-b + np.sqrt(np.maximum(disc, 0))) / c, -b / c)
    return np.clip(np.where(ok, s, 1.0), 0.0, MAX_SCALE)


def scale_map(values: np.ndarray, labels: np.ndarray, feather_px: float) -> np.ndarray:
    """(H, W) float32 per-region values feathered across borders: sum_k v_k w_k with w_k the
    region's one-hot blurred by feather_px and renormalised (augment.soft_regions' weights;
    blurring is linear, so two blurs give it), 1 away from every region."""
    n = len(values)
    face = (labels < n).astype(np.float32)
    v = np.where(labels < n, np.asarray(values, np.float32)[np.minimum(labels, n - 1)], 0).astype(np.float32)
    total = cv2.GaussianBlur(face, (0, 0), feather_px)
    out = cv2.GaussianBlur(v, (0, 0), feather_px) / np.maximum(total, 1e-6)
    return np.where(total > 1e-6, out, 1.0).astype(np.float32)


def apply(calibration: Calibration, fit_srgb: np.ndarray, refined_srgb: np.ndarray, labels: np.ndarray,
          feather_px: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Calibrated refined sRGB albedo (H, W, 3), the normals' factor map (H, W) and a report.

    fit_srgb: the regional fit (H, W, 3) sRGB, whose features predict the truth's energy;
    refined_srgb: the networks' output (H, W, 3) sRGB; labels (H, W) region index (other
    values: off the face); feather_px: the factors' blend across region borders (Gaussian sigma).
    The normals' factor is the one that would give the FIT's own albedo band the target
    energy: the bases draw pores and hairs into albedo and normals with the same modes, so the
    fit's normal band scaled by it has the detail the albedo is given (``normal_detail``).
    """
    f = labels.shape[0] / 1024
    k = calibration.weights.shape[0]
    inner = inner_labels(labels, k, BAND_SIGMA * f)
    target = calibration.target_scale * calibration.predict(features(fit_srgb, inner, k, f))
    x = np.asarray(refined_srgb, np.float32)
    high = x - cv2.GaussianBlur(x, (0, 0), HIGH_PASS_SIGMA * f)
    s = solve_scales(x - high, high, inner, target, f)
    fit = np.asarray(fit_srgb, np.float32)
    fit_high = fit - cv2.GaussianBlur(fit, (0, 0), HIGH_PASS_SIGMA * f)
    s_fit = solve_scales(fit - fit_high, fit_high, inner, target, f)
    out = np.clip(x - high + scale_map(s, labels, feather_px)[..., None] * high, 0, 1)
    return out, scale_map(s_fit, labels, feather_px), {"scales": s.round(3).tolist(), "fit_scales": s_fit.round(3).tolist(),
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
    inner = inner_labels(labels, len(regions), BAND_SIGMA * f)
    feats, energies = [], []
    for i in iterate(range(n_heads)):
        if i < len(store):
            true_a, true_n = (np.asarray(x, np.float32) for x in store.get(i))
        else:
            true_a, true_n, _ = augmented_head(store, regions, face, rng, augment or AugmentSettings())
        fit_a, _ = degrade(true_a, true_n, rng)
        feats.append(features(srgb_encode(fit_a).astype(np.float32), inner, len(regions), f))
        energies.append(band_energies(srgb_encode(true_a).astype(np.float32), inner, len(regions), f))
    return fit_model(feats, energies, ridge, target_scale)
