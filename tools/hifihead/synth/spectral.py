"""Skin color from two chromophores: melanin in the epidermis, haemoglobin in the dermis.

A physical-ish two-layer model evaluated at 400-700 nm every 10 nm (after Jacques 1998 and
Donner & Jensen 2006): the epidermis absorbs with eumelanin / pheomelanin (power laws) plus a
melanin-free baseline; the dermis absorbs with blood (Prahl's haemoglobin extinction, 150 g/L,
oxy/deoxy mix) plus the baseline, and scatters (reduced scattering ~ lambda^-1.4). The
dermis's diffuse reflectance is Kubelka-Munk's semi-infinite R = 1 + k - sqrt(k^2 + 2k),
k = 2 mu_a / mu_s'; light crosses the epidermis twice, and a little (2 %) is scattered back by
the epidermis itself. The spectrum is integrated with the CIE 1931 observer (Wyman et al. 2013
fit) under a 6504 K illuminant and expressed in linear sRGB, white balanced so that a
perfect white reflector is (1, 1, 1): a diffuse albedo, no specular, no lighting.

melanin: volume fraction of melanosomes in the epidermis, about 0.005 (very fair) to 0.5
(very dark); haemoglobin: blood volume fraction in the dermis, about 0.005-0.05 (lips 0.1+).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

WAVELENGTHS_NM = np.arange(400, 701, 10, dtype=np.float64)
# Prahl's molar extinction coefficients of haemoglobin, cm^-1 / (mol/L), at WAVELENGTHS_NM
_HBO2 = np.array([266232, 466840, 480360, 212400, 103292, 62816, 44480, 33209, 26629, 23684, 20932,
                  20035, 24202, 39956, 53236, 43016, 32613, 44496, 50104, 14400, 3200, 1506, 942, 610,
                  442, 368, 319.6, 294, 277.6, 276, 290], float)
_HB = np.array([223296, 303956, 407560, 528600, 413280, 103292, 23388.8, 16156, 14550, 11104, 20035,
                25773, 31589, 39036, 46592, 53412, 53788, 45072, 37020, 28324, 14677, 9443, 6509, 5148,
                4345, 3750, 3226, 2795, 2407, 2051, 1794], float)
_XYZ_TO_LINEAR_SRGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])
EPIDERMIS_MM = 0.1
EPIDERMAL_BACKSCATTER = 0.02


def _lobe(lam, mu, s1, s2):
    return np.exp(-0.5 * ((lam - mu) / np.where(lam < mu, s1, s2)) ** 2)


def _cie_xyz(lam: np.ndarray) -> np.ndarray:
    """CIE 1931 2-degree color matching functions (L, 3), Wyman-Sloan-Shirley multi-lobe fit."""
    x = (1.056 * _lobe(lam, 599.8, 37.9, 31.0) + 0.362 * _lobe(lam, 442.0, 16.0, 26.7)
         - 0.065 * _lobe(lam, 501.1, 20.4, 26.2))
    y = 0.821 * _lobe(lam, 568.8, 46.9, 40.5) + 0.286 * _lobe(lam, 530.9, 16.3, 31.1)
    z = 1.217 * _lobe(lam, 437.0, 11.8, 36.0) + 0.681 * _lobe(lam, 459.0, 26.0, 13.8)
    return np.stack([x, y, z], axis=-1)


def _illuminant(lam: np.ndarray, kelvin: float = 6504.0) -> np.ndarray:
    m = lam * 1e-9
    return 1.0 / (m ** 5 * (np.exp(1.4388e-2 / (m * kelvin)) - 1.0))


@cache
def _spectrum_to_rgb() -> np.ndarray:
    """(L, 3) weights: reflectance spectrum (..., L) @ weights = white-balanced linear sRGB."""
    w = _cie_xyz(WAVELENGTHS_NM) * _illuminant(WAVELENGTHS_NM)[:, None] @ _XYZ_TO_LINEAR_SRGB.T
    return w / w.sum(axis=0, keepdims=True)


def reflectance(melanin, haemoglobin, eumelanin_fraction=0.8, oxygenation=0.75) -> np.ndarray:
    """Diffuse reflectance spectra (..., L) for broadcastable chromophore arrays."""
    lam = WAVELENGTHS_NM
    cm = np.asarray(melanin, np.float64)[..., None]
    ch = np.asarray(haemoglobin, np.float64)[..., None]
    beta = np.asarray(eumelanin_fraction, np.float64)[..., None]
    sat = np.asarray(oxygenation, np.float64)[..., None]
    mu_eu = 6.6e11 * lam ** -3.33 / 10                                   # mm^-1 inside melanosomes
    mu_pheo = 2.9e15 * lam ** -4.75 / 10
    mu_base = (0.244 + 85.3 * np.exp(-(lam - 154) / 66.2)) / 10
    mu_blood = np.log(10) * (sat * _HBO2 + (1 - sat) * _HB) * (150 / 64500) / 10
    mu_epi = cm * (beta * mu_eu + (1 - beta) * mu_pheo) + (1 - cm) * mu_base
    mu_derm = ch * mu_blood + (1 - ch) * mu_base
    k = 2 * mu_derm / (4.6 * (lam / 500) ** -1.4)
    dermis = 1 + k - np.sqrt(k * k + 2 * k)
    through = np.exp(-2 * mu_epi * EPIDERMIS_MM) * dermis
    r = EPIDERMAL_BACKSCATTER
    return r + (1 - r) ** 2 * through / (1 - r * through)


def skin_rgb(melanin, haemoglobin, eumelanin_fraction=0.8, oxygenation=0.75) -> np.ndarray:
    """Linear sRGB diffuse albedo (..., 3) of skin with the given chromophores."""
    rgb = reflectance(melanin, haemoglobin, eumelanin_fraction, oxygenation) @ _spectrum_to_rgb()
    return np.clip(rgb, 0.0, 1.0)


@dataclass(frozen=True)
class SkinLUT:
    """Albedo table over log-spaced melanin x haemoglobin axes, for per-texel lookups."""

    table: np.ndarray          # (n_melanin, n_haemoglobin, 3) float32 linear RGB
    melanin_range: tuple[float, float]
    haemoglobin_range: tuple[float, float]

    def lookup(self, melanin: np.ndarray, haemoglobin: np.ndarray) -> np.ndarray:
        """Bilinear lookup for (H, W) chromophore maps -> (H, W, 3) float32 linear RGB."""
        def index(c, lo_hi, n):
            lo, hi = np.log(lo_hi[0]), np.log(lo_hi[1])
            x = (np.log(np.maximum(c, 1e-9)) - lo) * np.float32((n - 1) / (hi - lo))
            return np.clip(x, 0, n - 1).astype(np.float32)
        n_m, n_h = self.table.shape[:2]
        rows = index(melanin, self.melanin_range, n_m)
        cols = index(haemoglobin, self.haemoglobin_range, n_h)
        return cv2.remap(self.table, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def skin_lut(eumelanin_fraction: float, oxygenation: float, n: int = 96,
             melanin_range=(0.001, 0.8), haemoglobin_range=(0.001, 0.5)) -> SkinLUT:
    """A SkinLUT for one subject's eumelanin fraction and blood oxygenation."""
    m = np.geomspace(*melanin_range, n)
    h = np.geomspace(*haemoglobin_range, n)
    table = skin_rgb(m[:, None], h[None, :], eumelanin_fraction, oxygenation).astype(np.float32)
    return SkinLUT(table, tuple(melanin_range), tuple(haemoglobin_range))


