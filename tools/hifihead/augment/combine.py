"""One shape basis from a base model's whole-head modes and an augmented face basis.

An augmented package (``build-3dmm``) spans the face (face_A) well but is zero outside it (or,
with ``--extend-c harmonic``, carried over intermediate_C by a fall-off that knows nothing of
heads). The base model's modes (ICT's) move the whole head coherently. ``combine`` keeps both
without duplicated directions:

- the base's K0 modes, unchanged (coefficients 0..K0-1 are the base's, standard normal);
- the augmented modes' part on face_A that the base's modes do not span: each mode minus its
  least-squares projection onto the base's modes on face_A, then re-diagonalised (SVD of the
  K residuals): residual mode j is one standard deviation of the augmented distribution's
  residual (its variance after orthogonalisation), so its ridge prior N(0, 1) is proper;
  carried over the skin of intermediate_C by the biharmonic extension (``build.extend_over_c``:
  value and slope continue across face_A's border, zero at back_head_B);
- the mean: the augmented mean on face_A; outside it the base's mean moved by the base modes'
  least-squares prediction of the change from face_A, plus the residual change's extension.

Where a face mode's change implies a change of the forehead, temples or jaw that the base's
modes know (its projection), the base's whole-head modes carry it there; what only the
augmented basis knows fades out smoothly.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from ..model.package import MorphableModel
from .build import FACE_REGION, extend_over_c


def split_on_face(base_face: np.ndarray, fields: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(coefficients (M, K0), residuals (M, D)) of ``fields`` (M, D) against the span of the
    rows of ``base_face`` (K0, D): fields = coefficients @ base_face + residuals, residuals
    orthogonal to every row (least squares)."""
    q, r = np.linalg.qr(base_face.T)                 # (D, K0), (K0, K0)
    proj = fields @ q                                # (M, K0)
    coef = np.linalg.solve(r, proj.T).T
    return coef, fields - proj @ q.T


def residual_modes(residuals: np.ndarray, min_rms_m: float,
                   max_modes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(modes (J, D), sigmas (J,)): the principal directions of the residuals (K, D) of
    standard-normal modes, each scaled to one standard deviation (its singular value), in
    decreasing order; those whose per-vertex RMS (sigma / sqrt(D / 3)) is below ``min_rms_m``
    are dropped (directions the base already spans), and at most ``max_modes`` kept."""
    _, s, vt = np.linalg.svd(residuals, full_matrices=False)
    rms = s / np.sqrt(residuals.shape[1] / 3)
    keep = np.flatnonzero(rms >= min_rms_m)[:max_modes]
    return s[keep, None] * vt[keep], s[keep]


def combine(base: MorphableModel, augmented: MorphableModel, min_rms_m: float = 1e-6,
            max_modes: int | None = None) -> MorphableModel:
    """A copy of ``augmented`` whose identity basis (K0 + J, N, 3) is the base's K0 modes
    followed by the J augmented face directions orthogonal to them on face_A, carried over
    intermediate_C, and whose mean is as the module docstring says. Both packages must share
    the topology (the augmented one was built with ``--model`` = base). ``max_modes``: keep at
    most this many augmented directions (the largest; default all)."""
    if base.n_vertices != augmented.n_vertices or not np.array_equal(base.triangles, augmented.triangles):
        raise ValueError("base and augmented packages do not share a topology")
    n = base.n_vertices
    face = np.flatnonzero(np.asarray(base.regions[FACE_REGION]) > 0.5)
    u = np.asarray(base.identity, np.float64)                       # (K0, N, 3)
    w = np.asarray(augmented.identity, np.float64)[:, face].reshape(len(augmented.identity), -1)
    mu0 = np.asarray(base.mean, np.float64)
    change = (np.asarray(augmented.mean, np.float64)[face] - mu0[face]).reshape(1, -1)

    u_face = u[:, face].reshape(len(u), -1)
    _, res = split_on_face(u_face, w)
    modes, sigmas = residual_modes(res, min_rms_m, max_modes)
    c_mean, r_mean = split_on_face(u_face, change)

    fields = np.zeros((1 + len(modes), n, 3))
    fields[:, face] = np.concatenate([r_mean, modes]).reshape(-1, len(face), 3)
    fields += extend_over_c(base, fields)
    mean = mu0 + np.tensordot(c_mean[0], u, axes=1) + fields[0]
    identity = np.concatenate([u, fields[1:]]).astype(np.float32)

    manifest = json.loads(json.dumps(augmented.manifest))
    manifest["name"] = f"{augmented.manifest.get('name', 'augmented')}-combined"
    manifest["identity"] = {
        "file": "identity.npy", "count": int(len(identity)),
        "coefficients": "standard normal: each mode is one standard deviation",
        "region": (f"modes 0-{len(u) - 1}: {base.manifest.get('name', 'base')}'s whole-head modes; "
                   f"{len(u)}-{len(identity) - 1}: the augmented modes' part on '{FACE_REGION}' orthogonal to "
                   "them (re-diagonalised), carried over intermediate_C to zero at back_head_B"),
    }
    manifest["combined"] = {"base_model": base.manifest.get("name"), "base_modes": int(len(u)),
                            "augmented_modes": int(len(w)), "residual_modes": int(len(modes)),
                            "residual_sigma_rms_mm": [float(x) for x in sigmas / np.sqrt(len(face)) * 1e3],
                            "min_rms_m": min_rms_m, "max_modes": max_modes}
    return replace(augmented, mean=mean.astype(np.float32), identity=identity, manifest=manifest)
