"""What the refinement networks learn to undo: the regional fit of a truth map.

A degradation maps truth (albedo (R, R, 3) linear, normal (R, R, 3) unit) and a random
generator to the fitted (albedo, normal) at the same resolution, the networks' inputs.
Training uses the real regional fit (``regional_fit``): the augmented truth albedo is
reduced to the bases' low resolution, fitted with regional-fit's loss and synthesised at the
high resolution. ``blur`` is a stand-in for tests (no bases needed).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

Degradation = Callable[[np.ndarray, np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]]


def _unit(n: np.ndarray) -> np.ndarray:
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)).astype(np.float32)


def resize(img: np.ndarray, size: int) -> np.ndarray:
    """Square map to ``size``: area average when shrinking, bicubic when enlarging."""
    if img.shape[0] == size:
        return np.asarray(img, np.float32)
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_CUBIC
    return cv2.resize(np.asarray(img, np.float32), (size, size), interpolation=interp)


def blur(factor: int = 4) -> Degradation:
    """Stand-in: both maps reduced by ``factor`` and enlarged back (detail below that scale lost)."""
    def degrade(albedo: np.ndarray, normal: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        r = albedo.shape[0]
        return (np.clip(resize(resize(albedo, r // factor), r), 0, 1),
                _unit(resize(resize(normal, r // factor), r)))
    return degrade


def capture_blur(albedo_lo: np.ndarray, rng: np.random.Generator, max_sigma_px: float) -> np.ndarray:
    """The de-lit unwrap of a capture is softer than the truth reduced: a random Gaussian blur
    of up to ``max_sigma_px`` low-resolution texels."""
    sigma = float(rng.uniform(0, max_sigma_px))
    return albedo_lo if sigma < 0.05 else cv2.GaussianBlur(albedo_lo, (0, 0), sigma)


def regional_fit(bases, weight_lo: np.ndarray, max_blur_px: float = 0.7) -> Degradation:
    """The regional fit of regional-fit (hifihead.texture.regional), as at inference.

    bases: a ``texture.bases.RegionalBases``; weight_lo (lo, lo) float32 texel weights of the fit.
    """
    from ..texture import regional

    def degrade(albedo: np.ndarray, normal: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        lo = capture_blur(resize(albedo, bases.lo), rng, max_blur_px)
        coeffs = regional.fit_coefficients(bases, np.ascontiguousarray(lo, np.float32), weight_lo)
        a, n = regional.synthesize(bases, coeffs)
        return np.clip(np.asarray(a, np.float32), 0, 1), _unit(np.asarray(n, np.float32))
    return degrade
