"""augment.combine: the base's whole-head modes + the augmented face directions they lack."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hifihead.augment import combine as comb
from hifihead.model import package

from test_augment_border import _border_steps


def _bump(model, centre: int, height_m: float, width_m: float = 0.01) -> np.ndarray:
    """(N, 3) a smooth bump along the outward direction, cut to face_A (as build-3dmm's modes)."""
    mean = np.asarray(model.mean, np.float64)
    a = np.asarray(model.regions["face_A"]) > 0.5
    out = mean - mean[a].mean(axis=0)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    d2 = ((mean - mean[centre]) ** 2).sum(axis=1)
    return height_m * np.exp(-d2 / (2 * width_m ** 2))[:, None] * out * a[:, None]


@pytest.fixture(scope="module")
def packages(ict_model):
    """(base = ICT's first 12 modes, a small 'augmented' package: ICT's modes 0-5 cut to face_A
    (directions the base has) and 3 bumps on the face (directions it lacks), the mean moved by a
    bump)."""
    m = ict_model
    face = np.flatnonzero(np.asarray(m.regions["face_A"]) > 0.5)
    base = replace(m, identity=np.asarray(m.identity[:12]))
    a = (np.asarray(m.regions["face_A"]) > 0.5)[None, :, None]
    cut = np.asarray(m.identity[:6], np.float64) * a
    rng = np.random.default_rng(0)
    bumps = np.stack([_bump(m, c, 1e-3) for c in rng.choice(face, 3, replace=False)])
    aug = replace(m, identity=np.concatenate([cut, bumps]).astype(np.float32),
                  mean=(np.asarray(m.mean, np.float64) + _bump(m, face[len(face) // 2], 5e-4)).astype(np.float32),
                  manifest=json.loads(json.dumps(m.manifest)) | {"name": "tiny-augmented"})
    return base, aug, comb.combine(base, aug)


def _face_rows(model, basis: np.ndarray) -> np.ndarray:
    face = np.asarray(model.regions["face_A"]) > 0.5
    return np.asarray(basis, np.float64)[:, face].reshape(len(basis), -1)


def test_combined_keeps_the_base_and_adds_only_the_missing_face_directions(packages):
    base, aug, out = packages
    k0 = len(base.identity)
    assert np.array_equal(out.identity[:k0], base.identity)
    # the 6 cut ICT modes are in the base's span on face_A: only the 3 bumps' directions remain
    assert len(out.identity) == k0 + 3, len(out.identity)
    u, r = _face_rows(base, out.identity[:k0]), _face_rows(base, out.identity[k0:])
    cos = np.abs(u @ r.T) / np.outer(np.linalg.norm(u, axis=1), np.linalg.norm(r, axis=1))
    assert cos.max() < 1e-4, cos.max()                      # orthogonal on face_A (float32 storage)
    g = r @ r.T / np.outer(np.linalg.norm(r, axis=1), np.linalg.norm(r, axis=1))
    assert np.abs(g[~np.eye(3, dtype=bool)]).max() < 1e-4, g       # re-diagonalised
    # nothing of the augmented basis is lost on face_A: its modes are in the combined span
    w = _face_rows(base, aug.identity)
    c, *_ = np.linalg.lstsq(_face_rows(base, out.identity).T, w.T, rcond=None)
    lost = np.linalg.norm(w - c.T @ _face_rows(base, out.identity), axis=1) / np.linalg.norm(w, axis=1)
    assert lost.max() < 1e-4, lost
    # proper priors: the residual modes carry the augmented residual's variance, no more
    _, res = comb.split_on_face(u, w)
    assert np.isclose((r ** 2).sum(), (res ** 2).sum(), rtol=1e-4)
    face = np.asarray(base.regions["face_A"]) > 0.5
    assert np.allclose(out.mean[face], aug.mean[face], atol=1e-7)


def test_combined_modes_cross_the_border_smoothly_and_vanish_at_the_back(packages, ict_model):
    base, aug, out = packages
    k0 = len(base.identity)
    a = np.asarray(ict_model.regions["face_A"]) > 0.5
    b = (np.asarray(ict_model.regions["back_head_B"]) > 0) & ~a
    for mode in np.asarray(out.identity[k0:], np.float64):
        assert not mode[b].any()
        cut, inside = _border_steps(ict_model, mode * a[:, None])
        smooth, _ = _border_steps(ict_model, mode)
        assert smooth < 0.5 * cut, (smooth, cut, inside)   # achieved 0.10-0.20


def test_a_face_fit_predicts_the_rest_of_the_head_through_the_base_modes(packages, ict_model):
    """A head made of base modes + a face bump, fitted on face_A only (least squares): the plain
    augmented basis leaves intermediate_C at its mean; the combined one predicts it."""
    base, aug, out = packages
    m = ict_model
    a = np.asarray(m.regions["face_A"]) > 0.5
    c_only = (np.asarray(m.regions["intermediate_C"]) > 0) & ~a & ~(np.asarray(m.regions["back_head_B"]) > 0)
    rng = np.random.default_rng(1)
    coef = rng.standard_normal(12)
    truth = (np.asarray(m.mean, np.float64) + np.tensordot(coef, np.asarray(base.identity, np.float64), axes=1)
             + _bump(m, np.flatnonzero(a)[100], 8e-4))

    def c_error(model) -> float:
        basis = np.asarray(model.identity, np.float64)
        mu = np.asarray(model.mean, np.float64)
        x, *_ = np.linalg.lstsq(_face_rows(m, basis).T, (truth - mu)[a].ravel(), rcond=None)
        fit = mu + np.tensordot(x, basis, axes=1)
        return float(np.linalg.norm(fit - truth, axis=1)[c_only].mean())

    plain, combined = c_error(aug), c_error(out)
    # achieved: plain 4.99 mm, combined 0.079 mm (the bump's fall-off)
    assert combined < 0.1 * plain, (combined, plain)


def test_model_combine_cli_writes_a_loadable_package(packages, ict_model_dir, tmp_path, run_cli):
    base, aug, _ = packages
    aug_dir = package.save(aug, tmp_path / "aug", {"build-3dmm-log.json": b"{}\n"}).parent
    base_dir = package.save(base, tmp_path / "base", {}).parent
    r = run_cli("model", "combine", aug_dir, "--base", base_dir, "--out", tmp_path / "combined")
    assert r.exit_code == 0, r.output
    m = package.load(tmp_path / "combined")
    assert m.identity.shape == (15, base.n_vertices, 3) and m.manifest["combined"]["residual_modes"] == 3
    assert (tmp_path / "combined" / "build-3dmm-log.json").exists()


def test_max_modes_keeps_the_largest_augmented_directions(packages):
    base, aug, out = packages
    k0 = len(base.identity)
    two = comb.combine(base, aug, max_modes=2)
    assert len(two.identity) == k0 + 2 and two.manifest["combined"]["residual_modes"] == 2
    assert np.allclose(two.identity[k0:], out.identity[k0:k0 + 2], atol=1e-9)
    sig = out.manifest["combined"]["residual_sigma_rms_mm"]
    assert sig == sorted(sig, reverse=True)
