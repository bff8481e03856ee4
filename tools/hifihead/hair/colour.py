"""Hair colour: a two-pigment melanin model and its inverse.

A fibre's diffuse albedo is modelled as ``A * exp(-(e * EU + p * PH))`` with the eumelanin
and pheomelanin absorption coefficients at R, G, B published by d'Eon et al. 2011 ("An
energy-conserving hair reflectance model"); ``A`` is the albedo of an unpigmented fibre.
Fitting (e, p) to a measured linear RGB colour gives the "melanin-like" parameters of the
hair.json: e (darkness) and the pheomelanin share p / (e + p) (redness).
"""

from __future__ import annotations

import numpy as np

EUMELANIN = np.array([0.419, 0.697, 1.37])
PHEOMELANIN = np.array([0.187, 0.4, 1.05])
UNPIGMENTED = 0.85


def from_melanin(eumelanin: float, pheomelanin: float) -> np.ndarray:
    """Linear RGB (3,) of the pigment concentrations."""
    return UNPIGMENTED * np.exp(-(eumelanin * EUMELANIN + pheomelanin * PHEOMELANIN))


def to_melanin(rgb: np.ndarray) -> tuple[float, float]:
    """Non-negative (eumelanin, pheomelanin) whose colour is nearest ``rgb`` (3,) in log space."""
    b = -np.log(np.clip(np.asarray(rgb, np.float64), 1e-8, None) / UNPIGMENTED)
    x = _nnls2(np.stack([EUMELANIN, PHEOMELANIN], axis=1), b)
    return float(x[0]), float(x[1])


def _nnls2(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin |A x - b| over x >= 0 for A (M, 2), b (M,): the unconstrained solution when it
    is non-negative, else the best of the two one-pigment solutions (the optimum of a
    2-variable NNLS lies in the interior or on one axis; scipy's nnls alone costs this stage
    0.7 s of imports)."""
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    if (x >= 0).all():
        return x
    best, cost = np.zeros(2), float(b @ b)
    for k in range(2):
        a = A[:, k]
        xk = max(float(a @ b) / float(a @ a), 0.0)
        r = b - xk * a
        if float(r @ r) < cost:
            best, cost = np.eye(2)[k] * xk, float(r @ r)
    return best
