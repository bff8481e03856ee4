"""What a phone's colour camera and TrueDepth sensor do to a perfect rendering.

Colour: white balance and exposure, sRGB encoding, sensor noise, optional motion blur; JPEG
compression happens when the frame is written. Depth: noise growing with distance squared,
disparity quantisation, holes at grazing angles and silhouettes, flying pixels, a range limit.
Every function is pure: arrays in, arrays out, randomness from the given generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..color import srgb_encode


@dataclass(frozen=True)
class ColorSensor:
    wb_jitter: float = 0.05        # per-capture white-balance gain spread (fraction)
    exposure_jitter: float = 0.04  # per-frame exposure spread (fraction)
    noise_sigma: float = 0.012     # read noise, fraction of full scale (sRGB)
    shot_noise: float = 0.01       # signal-dependent part
    blur_fraction: float = 0.1     # share of frames with motion blur
    blur_length_px: tuple[float, float] = (7.0, 15.0)
    jpeg_quality: int = 90


@dataclass(frozen=True)
class DepthSensor:
    noise_k: float = 0.004         # depth noise sigma = k * z^2 (1 mm at 0.5 m)
    disparity_step: float = 1e-3   # quantisation step of 1/z, 1/m (0.25 mm at 0.5 m)
    grazing_cos: float = 0.2       # holes where the surface is this oblique to the ray
    silhouette_jump_m: float = 0.03  # depth discontinuity that counts as a silhouette
    flying_fraction: float = 0.3   # share of silhouette pixels that get in-between depths
    max_range_m: float = 1.2       # beyond this the sensor returns nothing
    portrait_step_m: float = 0.0   # > 0: Portrait-photo style depth, terraces of this step (iPhone
                                   # stills: ~1.1 mm at 0.45 m) then smoothed (``portrait_depth``)
    portrait_smooth_px: float = 1.5


def motion_blur(img: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    """Linear motion blur (H, W, C) along a direction, as from a fast head turn."""
    size = int(np.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    d = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))]) * (length_px / 2)
    cv2.line(kernel, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))), 1.0, 1)
    kernel /= kernel.sum()
    return cv2.filter2D(img.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)


def expose(linear_rgb: np.ndarray, wb_gains: np.ndarray, exposure: float, sensor: ColorSensor,
           rng: np.random.Generator, blur: tuple[float, float] | None = None) -> np.ndarray:
    """Linear radiance (H, W, 3) -> 8-bit sRGB image (H, W, 3) as the camera would record it."""
    img = linear_rgb * (wb_gains * exposure).astype(np.float32)[None, None, :]
    if blur is not None:
        img = motion_blur(img, *blur)
    enc = srgb_encode(img)
    sigma = np.sqrt(sensor.noise_sigma ** 2 + sensor.shot_noise ** 2 * enc)
    enc = enc + sigma * rng.standard_normal(enc.shape, dtype=np.float32)
    return np.clip(np.round(enc * 255), 0, 255).astype(np.uint8)


def degrade_depth(depth: np.ndarray, normal_cos: np.ndarray, sensor: DepthSensor,
                  rng: np.random.Generator) -> np.ndarray:
    """Ideal depth (H, W) metres, 0 = nothing -> what the sensor reports (0 = no depth).

    normal_cos: (H, W) |cos| of the angle between the surface normal and the viewing ray.
    """
    z = depth.astype(np.float32)
    valid = z > 0
    # silhouettes: pixels next to a large depth jump (4-neighbourhood)
    zp = np.pad(np.where(valid, z, np.float32(10.0)), 1, mode="edge")
    jump = np.zeros_like(valid)
    for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        jump |= np.abs(zp[1 + dy:1 + dy + z.shape[0], 1 + dx:1 + dx + z.shape[1]] - zp[1:-1, 1:-1]) > sensor.silhouette_jump_m
    jump &= valid
    # flying pixels: mixed foreground/background depth along silhouettes
    far = cv2.dilate(np.where(valid, z, 0).astype(np.float32), np.ones((3, 3), np.uint8))
    flying = jump & (rng.random(z.shape, dtype=np.float32) < sensor.flying_fraction)
    t = rng.random(z.shape, dtype=np.float32)
    z = np.where(flying, z * (1 - t) + far * t, z)
    holes = jump & ~flying
    # grazing angles: certain dropout below the threshold, likely just above it
    p_drop = np.clip((2 * sensor.grazing_cos - normal_cos) / sensor.grazing_cos, 0, 1)
    holes |= valid & (rng.random(z.shape, dtype=np.float32) < p_drop)
    # noise grows with z^2; slightly correlated over neighbouring pixels, as after the sensor's filtering
    noise = cv2.GaussianBlur(rng.standard_normal(z.shape, dtype=np.float32), (0, 0), 0.8) * 1.9
    z = z + np.float32(sensor.noise_k) * z * z * noise
    # quantisation in disparity
    with np.errstate(divide="ignore"):
        disp = np.where(z > 0, 1.0 / z, 0)
    disp = np.round(disp / sensor.disparity_step) * sensor.disparity_step
    with np.errstate(divide="ignore"):
        z = np.where(disp > 0, 1.0 / disp, 0)
    z[~valid | holes | (z > sensor.max_range_m)] = 0
    if sensor.portrait_step_m > 0:
        z = portrait_depth(z, sensor.portrait_step_m, sensor.portrait_smooth_px)
    return z.astype(np.float32)


def portrait_depth(depth: np.ndarray, step_m: float, smooth_px: float) -> np.ndarray:
    """Depth (H, W) metres (0 = none) as a Portrait photo stores it: quantised into terraces of
    ``step_m`` (coarsely coded disparity) and smoothed by a Gaussian of ``smooth_px`` over the
    valid pixels (the phone's filtering), which leaves banding and ridges, not white noise."""
    valid = depth > 0
    z = np.where(valid, np.round(depth / step_m) * step_m, 0).astype(np.float32)
    if smooth_px > 0:
        w = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), smooth_px)
        z = cv2.GaussianBlur(z, (0, 0), smooth_px) / np.maximum(w, 1e-6)
    return np.where(valid, z, 0).astype(np.float32)
