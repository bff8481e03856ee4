"""Colour encodings shared by every stage (sRGB transfer function, luminance)."""

from __future__ import annotations

import numpy as np


def _float(x) -> np.ndarray:
    """float64 input stays float64 (metrics); anything else becomes float32 (images)."""
    x = np.asarray(x)
    return x if x.dtype == np.float64 else x.astype(np.float32)


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1]; values outside are clipped."""
    x = np.asarray(np.clip(_float(linear), 0, 1))
    # in place, the linear toe last: the values of np.where(x <= 0.0031308, 12.92 x,
    # 1.055 x^(1/2.4) - 0.055) without its temporaries (a 1024 x 1024 RGB map 61 -> 45 ms)
    out = np.power(x, 1 / 2.4, out=np.empty_like(x))
    out *= 1.055
    out -= 0.055
    toe = x <= 0.0031308
    out[toe] = 12.92 * x[toe]
    return out


def srgb_encode_8bit(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] (values outside clipped) -> 8-bit sRGB uint8, rounded to nearest (even on
    ties): the PNG previews' encoding."""
    out = srgb_encode(linear)
    out *= 255
    return np.rint(out, out=out).astype(np.uint8)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] -> linear [0, 1]; values outside are clipped."""
    x = np.clip(_float(encoded), 0, 1)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(x.dtype)


def srgb_decode_8bit(image: np.ndarray) -> np.ndarray:
    """8-bit sRGB values 0..255 (..., C) -> linear float32 (..., C), ``srgb_decode(image / 255)``:
    uint8 images take the same values from a 256-entry table (no power function per pixel)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return _U8_TO_LINEAR[image]
    return srgb_decode(image.astype(np.float32) / 255.0)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative luminance (...,) of linear sRGB (..., 3+)."""
    return np.asarray(rgb)[..., :3] @ np.array([0.2126, 0.7152, 0.0722])


_U8_TO_LINEAR = srgb_decode(np.arange(256, dtype=np.float32) / 255.0)
