"""The numbers of a rig at its extremes: lid gaps at eyeBlink, the lip gap at mouthClose (with
jawOpen, as ARKit drives it), eyelid penetration into the eyeballs, and self-intersections
(crossing edges, measures.intersections) between lids and eyeballs, upper and lower lid,
lips and teeth, upper and lower lip, tongue and teeth. eye_penetration_mm is the deeper of a
lid vertex inside the eyeball and an eyeball vertex out through the lid.

``STAGE_POSES`` is what ``hifihead rig`` measures (fast); ``all_poses`` every target at 1
plus the combinations, for scripts/eval_rig.py.
"""

from __future__ import annotations

import numpy as np

from ..model.package import MorphableModel
from . import arkit, measures
from .anatomy import Anatomy, anatomy, part_triangles
from .build import Rig

STAGE_POSES = {
    "neutral": {},
    "eyeBlinkLeft": {"eyeBlinkLeft": 1.0}, "eyeBlinkRight": {"eyeBlinkRight": 1.0},
    "eyeLookDownLeft": {"eyeLookDownLeft": 1.0}, "eyeLookDownRight": {"eyeLookDownRight": 1.0},
    "eyeLookUpLeft": {"eyeLookUpLeft": 1.0}, "eyeLookUpRight": {"eyeLookUpRight": 1.0},
    "jawOpen": {"jawOpen": 1.0},
    "jawOpen+mouthClose": {"jawOpen": 1.0, "mouthClose": 1.0},
    "jawOpen+tongueOut": {"jawOpen": 1.0, "tongueOut": 1.0},
}


def all_poses() -> dict[str, dict[str, float]]:
    poses = {"neutral": {}}
    poses.update({n: {n: 1.0} for n in arkit.ARKIT_NAMES})
    poses.update({k: v for k, v in STAGE_POSES.items() if "+" in k})
    poses["jawOpen0.5+tongueOut"] = {"jawOpen": 0.5, "tongueOut": 1.0}
    return poses


class _Sets:
    """Triangle sets of the tests, once per topology."""

    def __init__(self, model: MorphableModel, anat: Anatomy):
        face = part_triangles(model, ["face"])
        self.face = face
        self.eyeball = {s: part_triangles(model, [f"eyeball_{s}"]) for s in ("left", "right")}
        self.lid = {s: measures.sub(face, anat.visible_lid[s]) for s in ("left", "right")}
        self.upper_lid = {s: measures.sub(face, anat.upper_lid[s]) for s in ("left", "right")}
        self.lower_lid = {s: measures.sub(face, anat.lower_lid[s]) for s in ("left", "right")}
        self.lips = measures.sub(face, np.r_[anat.upper_lip, anat.lower_lip])
        self.upper_lip = measures.sub(face, anat.upper_lip)
        self.lower_lip = measures.sub(face, anat.lower_lip)
        self.teeth = part_triangles(model, ["teeth"])
        self.tongue = measures.sub(part_triangles(model, ["gums_tongue"]), anat.tongue)


def _sides(weights: dict[str, float]) -> list[str]:
    names = " ".join(weights)
    return [s for s, tag in (("left", "Left"), ("right", "Right")) if tag in names]


def pose_metrics(v: np.ndarray, weights: dict[str, float], anat: Anatomy, sets: _Sets,
                 centres: dict[str, np.ndarray]) -> dict:
    """Metrics of one pose, the tests chosen by what the pose moves (all for neutral)."""
    names = " ".join(weights)
    eyes = _sides(weights) if names.startswith("eye") else ([] if weights else ["left", "right"])
    mouth = not weights or not names.startswith(("eye", "brow"))
    out: dict = {}
    if eyes:
        out["lids_eyeballs"] = sum(measures.intersections(v, sets.lid[s], sets.eyeball[s]) for s in eyes)
        out["lids_lids"] = sum(measures.intersections(v, sets.upper_lid[s], sets.lower_lid[s]) for s in eyes)
        out["eye_penetration_mm"] = max(max(measures.eye_penetration_mm(v, anat, sets.eyeball[s], s, centres[s]),
                                            measures.eyeball_outside_mm(v, anat, sets.lid[s], s, centres[s]))
                                        for s in eyes)
    if mouth:
        out["lips_teeth"] = measures.intersections(v, sets.lips, sets.teeth)
        out["lips_lips"] = measures.intersections(v, sets.upper_lip, sets.lower_lip)
    if "tongueOut" in weights:
        out["tongue_teeth"] = measures.intersections(v, sets.tongue, sets.teeth)
    return out


def rig_metrics(model: MorphableModel, rig: Rig, neutral: np.ndarray,
                poses: dict[str, dict[str, float]] | None = None) -> dict:
    """rig.json's metrics: lid_gap_mm {eyeBlinkLeft, eyeBlinkRight}, lip_gap_mm {mouthClose
    (with jawOpen), neutral}, self_intersections {pose: {test: crossing edges}},
    eye_penetration_mm {pose: mm}."""
    anat = anatomy(model)
    sets = _Sets(model, anat)
    poses = STAGE_POSES if poses is None else poses
    out = {"lid_gap_mm": {}, "lip_gap_mm": {}, "self_intersections": {}, "eye_penetration_mm": {}}
    for side, name in (("left", "eyeBlinkLeft"), ("right", "eyeBlinkRight")):
        out["lid_gap_mm"][name] = measures.lid_gap_mm(rig.pose(neutral, {name: 1.0}), anat, sets.eyeball[side], side)
    out["lip_gap_mm"]["mouthClose"] = measures.lip_gap_mm(rig.pose(neutral, STAGE_POSES["jawOpen+mouthClose"]),
                                                          anat, sets.face)
    out["lip_gap_mm"]["neutral"] = measures.lip_gap_mm(np.asarray(neutral, np.float64), anat, sets.face)
    for pose, weights in poses.items():
        m = pose_metrics(rig.pose(neutral, weights), weights, anat, sets, rig.eye_centres)
        if "eye_penetration_mm" in m:
            out["eye_penetration_mm"][pose] = m.pop("eye_penetration_mm")
        out["self_intersections"][pose] = m
    return out
