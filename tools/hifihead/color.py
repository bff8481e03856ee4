"""Colour encodings shared by every stage (sRGB transfer function, luminance)."""

from __future__ import annotations

import numpy as np


def _float(x) -> np.ndarray:
    """float64 input stays float64 (metrics); anything else becomes float32 (images)."""
    x = np.asarray(x)
    return x if x.dtype == np.float64 else x.astype(np.float32)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1]; values outside are clipped."""
    x = np.clip(_float(linear), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(x.dtype)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear [0, 1]; values outside are clipped."""
    x = np.clip(_float(encoded), 0, 1)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(x.dtype)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative luminance (...,) of linear sRGB (..., 3+)."""
    return np.asarray(rgb)[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
