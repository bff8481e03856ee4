"""Detail the capture can place: a band of a finer de-lit unwrap in the albedo, and the normal
map cut to the scale the fit can place.

The regional fit's detail finer than its low-resolution texel is other heads' detail at
other places (the modes' high part): on the tuning heads its band is uncorrelated with the
truth's outside the lips. The views' pixels (~0.7 mm on the face) do resolve a band just
below the fit's texel (256 px: ~1.1 mm): a de-lit unwrap at ``RESOLUTION`` (512, ~0.57 mm)
has the truth's detail between Gaussian sigma ``BAND`` = 2 and 4 texels at 1024 (0.56-1.1 mm)
in place (correlation with the truth's band 0.72 in the brows, 0.44 lips, 0.26-0.30 nose and
forehead). ``transfer`` replaces the fit's own band there with the unwrap's, times a gain
per region: the least-squares (Wiener) gain of the unwrap's band for the truth's, measured
on the tuning heads (seed 4000, docs/texture.md). Finer than that (the pores, the detail
ratio's band) the capture has nothing in place (correlation <= 0.05): that detail is
refine-maps' to draw.

The normal map's relief never reaches the images (the simulator shades with the mesh's
normals; real skin's pores are below the camera's pixel too), and the fit's normal detail
below its texel is, like the albedo's, other heads': every texel's tilt then adds to the
angular error (1.23 deg against 1.13 for a flat map on the tuning heads).
``smooth_normals`` keeps the fit's normals at and above one low-resolution texel only.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..color import srgb_decode, srgb_encode
from .regions import OUTSIDE

RESOLUTION = 512              # the de-lit unwrap of the detail band (texels of the UV tile)
BAND = (2 / 1024, 4 / 1024)   # Gaussian sigmas (fractions of the tile) bounding the band
# Least-squares gain of the unwrap's band for the truth's per region (sRGB, the fit's finer
# band kept), 4 tuning heads (seed 4000, docs/texture.md).
GAINS = {"brows": 1.15, "eyes": 0.10, "nose": 0.29, "lips": 0.20, "cheeks": 0.13, "forehead": 0.30,
         "beard": 0.43, "rest": 0.01}
# Regions that keep the fit's own band as well: in the lips it is the truth's (correlation 0.83
# on the tuning heads; its least-squares share 1.37 next to the unwrap's 0.20; elsewhere <= 0).
KEEP = {"lips": 1.0}
NORMAL_SIGMA = 0.004          # Gaussian sigma (fraction of the tile) of smooth_normals: 1 texel at 256


def gain_map(labels: np.ndarray, names: list[str], gains: dict[str, float]) -> np.ndarray:
    """(H, W) float32: each texel's region gain (0 off the charts and for regions not named)."""
    lut = np.zeros(256, np.float32)
    for k, name in enumerate(names):
        lut[k] = gains.get(name, 0.0)
    lut[OUTSIDE] = 0.0
    return lut[labels]


def transfer(albedo: np.ndarray, delit: np.ndarray, covered: np.ndarray, labels: np.ndarray, names: list[str],
             gains: dict[str, float] = GAINS, share: float = 1.0, fine: float = 1.0,
             keep: dict[str, float] = KEEP, band: tuple[float, float] = BAND) -> np.ndarray:
    """The fitted albedo (H, H, 3) linear with its band ``band`` replaced by ``share`` x the
    region gains x the same band of the de-lit unwrap ``delit`` (R, R, 3) linear (``covered``
    (R, R) bool: texels some view saw; elsewhere the fit stands in for it, so the band there
    is the fit's own times the gain). In sRGB, per texel on the charts (``labels`` (H, H), region
    index into ``names``): G2(a) + fine (a - G1(a)) + k (G1(a) - G2(a)) + c (G1(d) - G2(d)),
    G1 / G2 Gaussians of sigma band[0] / band[1] x H, k the region's ``keep`` share of the fit's
    own band. fine = 1 keeps the fit's finer detail, 0 drops it. Off the charts the fit is
    kept as it is (clipped to [0, 1]; not through the sRGB round trip, whose last bit depends on
    the CPU's power function). Returns (H, H, 3) float32 linear."""
    h = albedo.shape[0]
    fit = np.clip(albedo, 0, 1)
    a = srgb_encode(fit).astype(np.float32)
    d = srgb_encode(np.clip(cv2.resize(np.ascontiguousarray(delit, np.float32), (h, h), interpolation=cv2.INTER_LINEAR),
                            0, 1)).astype(np.float32)
    seen = cv2.resize(np.asarray(covered, np.uint8), (h, h), interpolation=cv2.INTER_NEAREST) > 0
    d = np.where(seen[..., None], d, a)
    s1, s2 = band[0] * h, band[1] * h
    a1, a2 = cv2.GaussianBlur(a, (0, 0), s1), cv2.GaussianBlur(a, (0, 0), s2)
    c = (share * gain_map(labels, names, gains))[..., None]
    k = gain_map(labels, names, keep)[..., None]
    out = a2 + fine * (a - a1) + k * (a1 - a2) + c * (cv2.GaussianBlur(d, (0, 0), s1) - cv2.GaussianBlur(d, (0, 0), s2))
    charts = (labels != OUTSIDE)[..., None]
    return np.where(charts, srgb_decode(np.clip(out, 0, 1)), fit).astype(np.float32)


def smooth_normals(normal: np.ndarray, sigma: float = NORMAL_SIGMA) -> np.ndarray:
    """Unit normals (H, H, 3) Gaussian-smoothed (sigma a fraction of the tile) and renormalised."""
    if sigma <= 0:
        return np.asarray(normal, np.float32)
    n = cv2.GaussianBlur(np.asarray(normal, np.float32), (0, 0), sigma * normal.shape[0])
    return (n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)).astype(np.float32)
