"""UV albedo score: a predicted albedo map against the ground-truth one, inside a mask.

Protocol:

1. Both maps as linear RGB float (EXR is linear already; PNG/JPEG are decoded from sRGB). A
   prediction of another resolution is resized to the GT's (cv2 INTER_AREA when shrinking,
   INTER_LINEAR when enlarging); so is the mask.
2. Normalisation (default ``gain``): albedo is only known up to the lighting's scale, so each
   channel of the prediction is multiplied by the least-squares gain
   g_c = sum(m p_c t_c) / sum(m p_c^2) that best matches it to the GT t inside the mask m.
   ``none`` skips it. The gains are reported.
3. Metrics inside the mask, on the normalised map:
   - PSNR (dB) on sRGB-encoded values clipped to [0, 1], peak 1, MSE over masked pixels and the
     three channels; identical maps give infinity (``None`` in the JSON report).
   - SSIM (Wang et al. 2004; Gaussian window sigma 1.5, 11x11, K1 0.01, K2 0.03, L 1) on the same
     sRGB values, per channel, averaged over the RGB channels; the local statistics are
     normalised convolutions over the mask (G(m x) / G(m)), so pixels outside the mask never
     leak into the windows of pixels inside; averaged over masked pixels. Implemented here with
     cv2.GaussianBlur (no extra dependency).
   - CIEDE2000 colour difference (Sharma, Wu, Dalal 2005) in CIELAB (D65, sRGB primaries) from
     the linear RGB values: mean, median, p90 over the mask; CIE76 (Euclidean Lab) mean as well.
The same metrics without normalisation are reported as ``raw``.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..color import srgb_decode, srgb_encode

SSIM_SIGMA = 1.5
SSIM_KSIZE = 11

# linear sRGB (D65) -> CIE XYZ
_RGB_TO_XYZ = np.array([[0.4124564, 0.3575761, 0.1804375],
                        [0.2126729, 0.7151522, 0.0721750],
                        [0.0193339, 0.1191920, 0.9503041]])
_WHITE_D65 = _RGB_TO_XYZ.sum(axis=1)


def linear_rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (..., 3) of linear sRGB (..., 3) under D65; negative values clipped to 0."""
    xyz = np.clip(np.asarray(rgb, np.float64), 0, None) @ _RGB_TO_XYZ.T / _WHITE_D65
    d = 6 / 29
    f = np.where(xyz > d ** 3, np.cbrt(xyz), xyz / (3 * d * d) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def ciede2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference (...,) of two CIELAB arrays (..., 3); kL = kC = kH = 1."""
    l1, a1, b1 = np.moveaxis(np.asarray(lab1, np.float64), -1, 0)
    l2, a2, b2 = np.moveaxis(np.asarray(lab2, np.float64), -1, 0)
    c_bar = 0.5 * (np.hypot(a1, b1) + np.hypot(a2, b2))
    g = 0.5 * (1 - np.sqrt(c_bar ** 7 / (c_bar ** 7 + 25.0 ** 7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    zero = (c1p * c2p) == 0
    dl = l2 - l1
    dc = c2p - c1p
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(zero, 0.0, dh)
    dH = 2 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh / 2))
    l_bar = 0.5 * (l1 + l2)
    cp_bar = 0.5 * (c1p + c2p)
    hsum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) <= 180, hsum / 2, np.where(hsum < 360, (hsum + 360) / 2, (hsum - 360) / 2))
    h_bar = np.where(zero, hsum, h_bar)
    t = (1 - 0.17 * np.cos(np.radians(h_bar - 30)) + 0.24 * np.cos(np.radians(2 * h_bar))
         + 0.32 * np.cos(np.radians(3 * h_bar + 6)) - 0.20 * np.cos(np.radians(4 * h_bar - 63)))
    d_theta = 30 * np.exp(-(((h_bar - 275) / 25) ** 2))
    r_c = 2 * np.sqrt(cp_bar ** 7 / (cp_bar ** 7 + 25.0 ** 7))
    s_l = 1 + 0.015 * (l_bar - 50) ** 2 / np.sqrt(20 + (l_bar - 50) ** 2)
    s_c = 1 + 0.045 * cp_bar
    s_h = 1 + 0.015 * cp_bar * t
    r_t = -np.sin(np.radians(2 * d_theta)) * r_c
    return np.sqrt((dl / s_l) ** 2 + (dc / s_c) ** 2 + (dH / s_h) ** 2 + r_t * (dc / s_c) * (dH / s_h))


def gain_match(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-channel least-squares gains (3,) with gains * pred ~ gt inside mask (H, W)."""
    p, t = pred[mask].astype(np.float64), gt[mask].astype(np.float64)
    return (p * t).sum(axis=0) / np.maximum((p * p).sum(axis=0), 1e-30)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray, peak: float = 1.0) -> float:
    """PSNR (dB) of (H, W, 3) images over masked pixels; inf when they agree exactly."""
    mse = float(((a[mask] - b[mask]) ** 2).mean())
    return float("inf") if mse == 0 else float(10 * np.log10(peak * peak / mse))


def _blur(x: np.ndarray) -> np.ndarray:
    # zero outside the image, like outside the mask: the normalised convolution handles both
    return cv2.GaussianBlur(x, (SSIM_KSIZE, SSIM_KSIZE), SSIM_SIGMA, borderType=cv2.BORDER_CONSTANT)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray, data_range: float = 1.0) -> float:
    """Masked SSIM of (H, W, C) images in [0, data_range], mean over channels and masked pixels."""
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    m = mask.astype(np.float64)
    wsum = np.maximum(_blur(m), 1e-12)[..., None]
    a = np.asarray(a, np.float64) * m[..., None]
    b = np.asarray(b, np.float64) * m[..., None]
    mu_a, mu_b = _blur(a) / wsum, _blur(b) / wsum
    var_a = _blur(a * a) / wsum - mu_a ** 2
    var_b = _blur(b * b) / wsum - mu_b ** 2
    cov = _blur(a * b) / wsum - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return float(s[mask].mean())


def _metrics(pred: np.ndarray, gt_srgb: np.ndarray, gt_lab: np.ndarray, mask: np.ndarray) -> tuple[dict, np.ndarray]:
    """Metrics of a linear map (H, W, 3) against the GT given as sRGB (H, W, 3) and masked Lab (M, 3)."""
    ps = srgb_encode(pred)
    lab_p = linear_rgb_to_lab(pred[mask])
    de = ciede2000(lab_p, gt_lab)
    value = psnr(ps, gt_srgb, mask)
    out = {
        "psnr_db": None if np.isinf(value) else value,
        "mse_srgb": float(((ps[mask] - gt_srgb[mask]) ** 2).mean()),
        "ssim": ssim(ps, gt_srgb, mask),
        "ciede2000": {"mean": float(de.mean()), "median": float(np.median(de)), "p90": float(np.percentile(de, 90))},
        "cie76_mean": float(np.linalg.norm(lab_p - gt_lab, axis=1).mean()),
    }
    de_map = np.zeros(mask.shape)
    de_map[mask] = de
    return out, de_map


def score(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, normalise: str = "gain") -> tuple[dict, np.ndarray]:
    """Texture metrics of linear RGB maps pred, gt (H, W, 3) inside mask (H, W) bool.

    Returns (report dict, per-pixel CIEDE2000 map (H, W) of the normalised prediction, 0 outside).
    """
    if normalise not in ("gain", "none"):
        raise ValueError(f"unknown normalisation {normalise!r}")
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("the mask selects no pixel")
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    gains = gain_match(pred, gt, mask) if normalise == "gain" else np.ones(3)
    gt_srgb, gt_lab = srgb_encode(gt), linear_rgb_to_lab(gt[mask])
    normalised, de_map = _metrics(pred * gains, gt_srgb, gt_lab, mask)
    raw, _ = _metrics(pred, gt_srgb, gt_lab, mask)
    report = {
        "normalisation": {"method": normalise, "gains_rgb": gains.tolist()},
        "n_pixels": int(mask.sum()),
        "mask_fraction": float(mask.mean()),
        "normalised": normalised,
        "raw": raw,
    }
    return report, de_map


def fit_to(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize an image (h, w[, C]) to (H, W): INTER_AREA when shrinking, else INTER_LINEAR."""
    if img.shape[:2] == tuple(shape):
        return img
    shrink = img.shape[0] > shape[0] or img.shape[1] > shape[1]
    return cv2.resize(np.ascontiguousarray(img, np.float32), (shape[1], shape[0]),
                      interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


# --- files ----------------------------------------------------------------------------------

def load_map(path) -> tuple[np.ndarray, np.ndarray | None]:
    """A UV map as linear RGB float32 (H, W, 3) and its alpha (H, W) or None.

    EXR is taken as linear; PNG/JPEG (8 or 16 bit) as sRGB-encoded. Grey maps become RGB.
    """
    from pathlib import Path

    from .. import artefacts
    from ..errors import InputError
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found")
    if path.suffix.lower() == ".exr":
        img = artefacts.read_exr(path).astype(np.float32)
        linear = True
    else:
        raw = artefacts.read_image(path)
        if raw.dtype not in (np.uint8, np.uint16):
            raise InputError(path, f"unsupported image type {raw.dtype}")
        img = raw.astype(np.float32) / np.iinfo(raw.dtype).max
        linear = False
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[2] not in (1, 2, 3, 4):
        raise InputError(path, f"expected 1-4 channels, got {img.shape[2]}")
    alpha = img[..., 3] if img.shape[2] == 4 else (img[..., 1] if img.shape[2] == 2 else None)
    rgb = img[..., :3] if img.shape[2] >= 3 else np.repeat(img[..., :1], 3, axis=2)
    if not np.isfinite(rgb).any():
        raise InputError(path, "no finite pixel values")
    return (rgb if linear else srgb_decode(rgb).astype(np.float32)), alpha


def load_mask(path) -> np.ndarray:
    """A mask (H, W) bool from a PNG/JPEG/EXR: a pixel is in when its first channel is > 0.5
    of full scale (or alpha, when the file has one and it is not opaque everywhere)."""
    from pathlib import Path

    from .. import artefacts
    from ..errors import InputError
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found")
    if path.suffix.lower() == ".exr":
        img = artefacts.read_exr(path).astype(np.float32)
    else:
        raw = artefacts.read_image(path)
        img = raw.astype(np.float32) / np.iinfo(raw.dtype).max
    if img.ndim == 3:
        if img.shape[2] in (2, 4) and (img[..., -1] < 0.5).any():
            img = img[..., -1]
        else:
            img = img[..., 0]
    return img > 0.5


def default_mask(pred: np.ndarray, pred_alpha: np.ndarray | None, gt: np.ndarray, gt_alpha: np.ndarray | None) -> np.ndarray:
    """Pixels (H, W) where both maps have content: finite, alpha > 0.5 where there is an
    alpha channel, and not black (a UV map is black where nothing was painted)."""
    m = np.isfinite(pred).all(axis=2) & np.isfinite(gt).all(axis=2)
    m &= (np.nan_to_num(pred).max(axis=2) > 0) & (np.nan_to_num(gt).max(axis=2) > 0)
    for a in (pred_alpha, gt_alpha):
        if a is not None:
            m &= a > 0.5
    return m
