"""optimize's inputs and the settings they imply, without torch: the views' crops at
fit-init's poses, and the settings a single view or a smiling front view switches (read by
the stage before torch is imported, and by its geometry worker, ``geometry_worker``)."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model import package
from . import crops as C
from .settings import Settings

VIEWS_FORMAT = "hifihead.views/1"
INIT_FORMAT = "hifihead.fit-init/1"


def load_inputs(views_dir: Path, init_dir: Path, s: Settings) -> tuple[dict, dict, list[C.ViewCrop], list[str]]:
    """views.json + fit-init.json -> the crops of the selected groups (fit-init poses)."""
    vdoc = artefacts.read_json(views_dir / "views.json", VIEWS_FORMAT)
    idoc = artefacts.read_json(init_dir / "fit-init.json", INIT_FORMAT)
    poses = {p["group"]: p for p in idoc["poses"]}
    notes = []
    chosen = []
    for v in vdoc["views"]:
        g = v["group"]
        if s.views is not None and g not in s.views:
            continue
        if g not in poses:
            notes.append(f"view {g}: no fit-init pose, left out")
            continue
        chosen.append((v, poses[g]["model_to_camera"]))
    if s.views is not None:
        present = {v["group"] for v, _ in chosen}
        notes += [f"view {g}: requested but not in the inputs" for g in s.views if g not in present]
    if not chosen:
        raise InputError(views_dir / "views.json", f"no usable view (requested {s.views or 'all'}; "
                         f"fit-init has {sorted(poses)})")
    crops = [C.load_view(views_dir, v, T, size=s.crop_size, scale=s.crop_scale, face_grow=s.depth_mask_grow,
                         hair=s.facial_hair, hair_margin=s.facial_hair_margin) for v, T in chosen]
    notes += [f"view {c.group}: {int(c.hair_mask.sum())} facial-hair pixels left out of the depth and RGB losses"
              for c in crops if c.hair_mask is not None and c.hair_mask.any()]
    return vdoc, idoc, crops, notes


def single_view_settings(s: Settings, n_views: int) -> tuple[Settings, list[str]]:
    """With one view (a still) nothing constrains the shape but that view's depth: switch
    expression absorption on (``single_view.expressions``, unless expressions are set), multiply
    the shape prior (shape_reg and the refinement's sigma^2) by ``single_view.prior`` and give
    landmarks and identity their single-view weights."""
    if n_views != 1:
        return s, []
    s = copy.deepcopy(s)
    sv = s.single_view
    notes = []
    if not s.expressions and sv.expressions:
        s.expressions = list(sv.expressions)
        notes.append(f"one view: expressions {', '.join(s.expressions)} absorb a slight expression")
    s.weights.shape_reg *= sv.prior
    s.refine.sigma_mm *= math.sqrt(sv.prior)
    s.weights.landmarks, s.weights.identity, s.identity_every = sv.landmarks, sv.identity, sv.identity_every
    notes.append(f"one view: shape prior x {sv.prior:g}, landmark weight {sv.landmarks:g}, identity weight "
                 f"{sv.identity:g} every {sv.identity_every} steps")
    return s, notes


# mouth landmarks the smile test reads: the corners, the upper lip (outer 48-54, inner 60-64);
# the lower lip is left out (a beard hides it)
SMILE_POINTS = np.r_[48:55, 60:65]


def _mouth_features(P: np.ndarray, up: float) -> np.ndarray:
    """(..., 68, >= 2) landmarks -> (..., 2 * len(SMILE_POINTS)) mouth points in a frame of the
    eyes: origin at the outer eye corners' midpoint, x along 36 -> 45, unit = their distance,
    y up (``up`` = -1 for image coordinates, y down; 1 for the model's)."""
    P = np.asarray(P, np.float64)[..., :2]
    a, b = P[..., 36, :], P[..., 45, :]
    iod = np.linalg.norm(b - a, axis=-1)[..., None]
    ex = (b - a) / iod
    ey = np.stack([-ex[..., 1], ex[..., 0]], -1)
    d = P[..., SMILE_POINTS, :] - ((a + b) / 2)[..., None, :]
    u = np.einsum("...pk,...k->...p", d, ex) / iod
    v = up * np.einsum("...pk,...k->...p", d, ey) / iod
    return np.concatenate([u, v], -1)


def smile_score(p68: np.ndarray, model: package.MorphableModel, identity: np.ndarray | None = None,
                landmark_sd: float = 0.02) -> float:
    """mouthSmile weight that a front view's 68 landmarks (68, 2; image px, y down) show against
    the neutral face of ``identity`` (K,) (fit-init's; None: the mean face).

    The upper mouth's points in the eyes' frame (``_mouth_features``) are explained, linearised
    at that neutral face, by an identity change (prior N(0, 1) per mode: what fit-init's shape
    may still be off by), landmark noise (``landmark_sd`` x the eye distance) and a weight e of
    mouthSmile_L + mouthSmile_R; e is their generalised least-squares estimate (the identity's
    covariance as noise): a wide or upturned mouth that an identity explains scores ~0, so a
    smile is told from the identity's own mouth by its shape, not by a population z-score."""
    lm = np.asarray(model.vertex_sets["landmarks68"])
    B = np.asarray(model.identity[:, lm], np.float64)
    ref = np.asarray(model.mean, np.float64)[lm]
    if identity is not None:
        ref = ref + np.tensordot(np.asarray(identity, np.float64), B[:len(identity)], axes=1)
    names = model.expression_names
    smile = sum(np.asarray(model.expressions[names.index(n)], np.float64)[lm] for n in ("mouthSmile_L", "mouthSmile_R"))
    f0 = _mouth_features(ref, 1.0)
    J_id = _mouth_features(ref[None] + B, 1.0) - f0             # (K, F): one sd of each mode
    j_s = _mouth_features(ref + smile, 1.0) - f0                # (F,): weight 1 of both smiles
    r = _mouth_features(p68, -1.0) - f0
    if not np.isfinite(r).all():
        return float("nan")
    cov = J_id.T @ J_id + landmark_sd ** 2 * np.eye(len(f0))
    ci = np.linalg.solve(cov, np.stack([j_s, r], 1))
    return float(j_s @ ci[:, 1] / (j_s @ ci[:, 0]))


def multiview_settings(s: Settings, views: list[C.ViewCrop], model: package.MorphableModel,
                       identity: np.ndarray) -> tuple[Settings, list[str]]:
    """With several views and no ``expressions`` set, ``absorb_expressions`` are on (prior
    ``weights.expression_reg``) when the front view's landmarks show a smile against fit-init's
    neutral face ``identity`` (``smile_score``, the mouthSmile weight they show, above
    ``absorb_smile_weight``): it then moves expression weights, not the identity (the output
    mesh stays neutral). Off for a neutral mouth: the expression shapes would otherwise
    soak up identity."""
    if len(views) < 2 or s.expressions or not s.absorb_expressions:
        return s, []
    front = next((v for v in views if v.group == "front"), views[0])
    z = smile_score(front.p68, model, identity)
    if not z > s.absorb_smile_weight:
        return s, []
    s = copy.deepcopy(s)
    s.expressions = list(s.absorb_expressions)
    return s, [f"landmarks show a smile (mouthSmile {z:.2f}): expressions {', '.join(s.expressions)} absorb it "
               f"(prior {s.weights.expression_reg:g})"]


def _fit_vector(values, n: int) -> np.ndarray:
    out = np.zeros(n)
    if values:
        v = np.asarray(values, np.float64)[:n]
        out[: len(v)] = v
    return out
