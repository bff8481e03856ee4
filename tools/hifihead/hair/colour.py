"""Hair colour: a two-pigment melanin model and its inverse.

A fibre's diffuse albedo is modelled as ``A * exp(-(e * EU + p * PH))`` with the eumelanin
and pheomelanin absorption coefficients at R, G, B published by d'Eon et al. 2011 ("An
energy-conserving hair reflectance model"); ``A`` is the albedo of an unpigmented fibre.
Fitting (e, p) to a measured linear RGB colour gives the "melanin-like" parameters of the
hair.json: e (darkness) and the pheomelanin share p / (e + p) (redness).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

EUMELANIN = np.array([0.419, 0.697, 1.37])
PHEOMELANIN = np.array([0.187, 0.4, 1.05])
UNPIGMENTED = 0.85


def from_melanin(eumelanin: float, pheomelanin: float) -> np.ndarray:
    """Linear RGB (3,) of the pigment concentrations."""
    return UNPIGMENTED * np.exp(-(eumelanin * EUMELANIN + pheomelanin * PHEOMELANIN))


def to_melanin(rgb: np.ndarray) -> tuple[float, float]:
    """Non-negative (eumelanin, pheomelanin) whose colour is nearest ``rgb`` (3,) in log space."""
    b = -np.log(np.clip(np.asarray(rgb, np.float64), 1e-8, None) / UNPIGMENTED)
    x, _ = nnls(np.stack([EUMELANIN, PHEOMELANIN], axis=1), b)
    return float(x[0]), float(x[1])
