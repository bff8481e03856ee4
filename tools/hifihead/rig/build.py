"""The 52 ARKit targets (52, N, 3) for one completed head, and the numbers that judge them.

Per target (see arkit.name_table): the skin and the parts riding on the lids take the ICT
source(s) transferred by the chosen method; eyeballs, teeth and gums_tongue move only where
a target moves them, rigidly:
- eyeLook*: the eyeball rotated about its centre by arkit.GAZE_DEG (exact rotation at 1);
- jawOpen / jawLeft / jawRight / jawForward: the jaw set (lower teeth, lower gums, tongue;
  anatomy.jaw_weight) moved by ICT's lower-teeth motion (a rigid fit) re-centred on this
  head's jaw pivot; vertices between skull and jaw (the throat) take their share of it;
- eyeBlink: ICT's blink leaves a slit (0.9 mm on its own mean head); the upper lid's blink
  motion (weight 1 up to 4 rings from the eye hole, fading to 0 at anatomy.LID_RINGS; lashes
  and lid parts carried) is scaled by the first of LID_OVERCLOSE that closes the gap to
  LID_GAP_GOAL_MM, measured on this head (measures.lid_gap_mm), else by the one that leaves
  the smallest gap (lids that pass each other measure open again);
- mouthClose: likewise scaled (the first of LIP_OVERCLOSE, stronger then weaker) until, with
  jawOpen at 1, the lips are within LIP_GAP_GOAL_MM (measures.lip_gap_mm), else the scale
  with the smallest gap;
- tongueOut: the tongue's front pushed forward, smoothly from its root, so that with jawOpen
  at 1 its tip passes the middle of the incisors' opening and ends TONGUE_REACH_M in front
  of the lower lip.
ICT's own small offsets on eyeballs, teeth and gums (<= 0.3 mm, in shapes that do not move
them) are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.package import MorphableModel
from ..register.rigid import apply
from . import arkit, transfer
from . import measures
from .anatomy import LID_RINGS, Anatomy, anatomy, expression, jaw_motion, part_triangles

METHODS = ("additive", "deformation-transfer")
TONGUE_FIXED = 0.35        # back share of the tongue's length that tongueOut leaves in place
TONGUE_REACH_M = 0.012     # tongue tip beyond the lower lip's front at jawOpen + tongueOut
LID_GAP_GOAL_MM = 0.25     # eyeBlink's upper lid is lowered further until the gap is this small
LID_OVERCLOSE = np.arange(1.0, 1.301, 0.025)   # upper-lid blink scales tried, in order
LIP_GAP_GOAL_MM = 0.3      # mouthClose (with jawOpen) is strengthened until the lips are this close
LIP_OVERCLOSE = np.r_[np.arange(1.0, 1.301, 0.025), np.arange(0.975, 0.899, -0.025)]  # weaker last


@dataclass
class Rig:
    """targets (52, N, 3) float32 offsets in ARKit order; what was used to make them."""

    targets: np.ndarray
    method: str
    eye_centres: dict[str, np.ndarray]
    jaw_pivot: np.ndarray
    jaw_pivot_source: str
    gaze_deg: dict[str, float]
    lid_scale: dict[str, float]       # left, right: eyeBlink's upper-lid scale; mouth: mouthClose's
    table: dict[str, arkit.Source]
    notes: list[str] = field(default_factory=list)

    def target(self, name: str) -> np.ndarray:
        return self.targets[arkit.ARKIT_NAMES.index(name)]

    def pose(self, neutral: np.ndarray, weights: dict[str, float]) -> np.ndarray:
        v = np.asarray(neutral, np.float64).copy()
        for k, w in weights.items():
            v += w * self.target(k)
        return v


def _rotation(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def gaze_rotation(name: str) -> np.ndarray:
    """(3, 3) eyeball rotation of an eyeLook target at weight 1 (model frame: +z = forward).
    Up tips the cornea to +y, Out turns it away from the nose (+x for the left eye)."""
    side = "Left" if name.endswith("Left") else "Right"
    direction = name[len("eyeLook"):-len(side)]
    deg = arkit.GAZE_DEG[direction]
    if direction in ("Up", "Down"):
        return _rotation("x", -deg if direction == "Up" else deg)
    outward = 1.0 if side == "Left" else -1.0           # the left eye's outside is +x
    return _rotation("y", deg * outward * (1.0 if direction == "Out" else -1.0))


def derive_pivot(model: MorphableModel, anat: Anatomy, neutral: np.ndarray) -> np.ndarray:
    """This head's jaw pivot when head.json has none: the mean head's pivot (the point of
    ICT's jawOpen rotation axis nearest the lower teeth) moved with this head's lower teeth."""
    t = jaw_motion(model, "jawOpen", anat.lower_teeth)
    r = t[:3, :3]
    c = model.mean[anat.lower_teeth].astype(np.float64).mean(0)
    m = np.vstack([r - np.eye(3), 1e-3 * np.eye(3)])
    pivot_mean = np.linalg.lstsq(m, np.concatenate([-t[:3, 3], 1e-3 * c]), rcond=None)[0]
    shift = neutral[anat.lower_teeth].mean(0) - model.mean[anat.lower_teeth].astype(np.float64).mean(0)
    return pivot_mean + shift


def _jaw_offsets(model: MorphableModel, anat: Anatomy, neutral: np.ndarray, pivot: np.ndarray,
                 name: str) -> np.ndarray:
    """(J, 3) offsets of anat.jaw_vertices: ICT's rigid lower-teeth motion about ``pivot``."""
    t = jaw_motion(model, name, anat.lower_teeth)
    r = t[:3, :3]
    # the same rotation about the mean head's lower-teeth centroid plus what remains as a
    # translation, moved to this head: the motion of the pivot itself is kept
    c_mean = derive_pivot(model, anat, model.mean.astype(np.float64))
    slide = apply(t, c_mean[None])[0] - c_mean
    p = neutral[anat.jaw_vertices]
    moved = (p - pivot) @ r.T + pivot + slide
    return anat.jaw_weight[anat.jaw_vertices, None] * (moved - p)


def _tongue_out(anat: Anatomy, neutral: np.ndarray, jaw_open: np.ndarray) -> np.ndarray:
    """(T, 3) tongueOut offsets of anat.tongue (``jaw_open``: the jawOpen target (N, 3))."""
    p = neutral[anat.tongue]
    z0, z1 = p[:, 2].min(), p[:, 2].max()
    s = np.clip((p[:, 2] - (z0 + TONGUE_FIXED * (z1 - z0))) / ((1 - TONGUE_FIXED) * (z1 - z0)), 0, 1)
    s = s * s * (3 - 2 * s)                                        # smoothstep from the root
    tip = s > 0.9
    lower_lip_front = neutral[anat.lower_lip, 2].max()
    forward = lower_lip_front + TONGUE_REACH_M - z1
    teeth = anat.lower_teeth
    upper_tip = neutral[anat.upper_teeth, 1].min()
    lower_tip = (neutral[teeth] + jaw_open[teeth])[:, 1].max()
    tip_y = (p[tip] + jaw_open[anat.tongue][tip])[:, 1].mean()
    drop = 0.5 * (upper_tip + lower_tip) - tip_y
    return s[:, None] * np.array([0.0, drop, forward])


def close_lids(anat: Anatomy, neutral: np.ndarray, blink: np.ndarray, side: str,
               eye_triangles: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The eyeBlink target (N, 3) with its upper lid lowered until the lids close; returns
    (target, scale used, lid gap mm)."""
    w = np.zeros(len(neutral))
    up = anat.upper_lid[side]
    w[up] = np.clip((LID_RINGS - anat.lid_ring[up]) / (LID_RINGS - 4), 0.0, 1.0)
    w[anat.attached] = transfer.carry(anat.attached, anat.skin, neutral, w[None, :, None])[0, :, 0]
    best = (np.inf, 1.0)
    for beta in LID_OVERCLOSE:
        gap = measures.lid_gap_mm(neutral + blink * (1 + (beta - 1) * w)[:, None], anat, eye_triangles, side)
        best = min(best, (gap, beta))
        if gap <= LID_GAP_GOAL_MM:
            break
    gap, beta = best
    return blink * (1 + (beta - 1) * w)[:, None], float(beta), gap


def close_lips(anat: Anatomy, neutral: np.ndarray, jaw_open: np.ndarray, close: np.ndarray,
               face_triangles: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The mouthClose target (N, 3) scaled until the lips meet at jawOpen + mouthClose;
    returns (target, scale used, lip gap mm)."""
    best = (np.inf, 1.0)
    for beta in LIP_OVERCLOSE:
        gap = measures.lip_gap_mm(neutral + jaw_open + beta * close, anat, face_triangles)
        best = min(best, (gap, beta))
        if gap <= LIP_GAP_GOAL_MM:
            break
    gap, beta = best
    return beta * close, float(beta), gap


def build(model: MorphableModel, neutral: np.ndarray, method: str, eye_centres: dict[str, np.ndarray],
          pivot: np.ndarray | None = None) -> Rig:
    """The rig of a head ``neutral`` (N, 3) of the model's topology."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}")
    anat = anatomy(model)
    neutral = np.asarray(neutral, np.float64)
    table = arkit.name_table()
    sources = sorted({n for s in table.values() if s.ict for n in s.ict})
    ict = np.stack([expression(model, n) for n in sources])                     # (K, N, 3)
    skin_off = ict.copy()
    if method == "deformation-transfer":
        dt = transfer.prepare(neutral, anat.skin_triangles, transfer.still_vertices(ict))
        # mouthClose only means something on top of jawOpen: transfer the combined pose and
        # take jawOpen's transfer off it, so that the two still cancel at the lips
        combo = ict[sources.index("jawOpen")] + ict[sources.index("mouthClose")]
        mean = model.mean.astype(np.float64)
        solved = dt.solve(mean, mean[None] + np.concatenate([ict, combo[None]]))
        solved, combo_solved = solved[:-1], solved[-1]
        solved[sources.index("mouthClose")] = combo_solved - solved[sources.index("jawOpen")]
        skin_off[:, anat.skin] = solved[:, anat.skin]
        correction = solved - ict
        skin_off[:, anat.attached] = ict[:, anat.attached] + transfer.carry(anat.attached, anat.skin, neutral, correction)
    moving = np.zeros(model.n_vertices, bool)
    moving[anat.skin] = moving[anat.attached] = True
    skin_off[:, ~moving] = 0.0
    by_name = dict(zip(sources, skin_off))

    notes = []
    pivot_source = "head.json parts.teeth_lower.pivot"
    if pivot is None:
        pivot = derive_pivot(model, anat, neutral)
        pivot_source = "derived: the mean head's jawOpen pivot moved with this head's lower teeth"
        notes.append("head.json has no jaw pivot; " + pivot_source)
    targets = np.zeros((len(arkit.ARKIT_NAMES), model.n_vertices, 3))
    for i, name in enumerate(arkit.ARKIT_NAMES):
        src = table[name]
        if src.ict:
            targets[i] = sum(by_name[n] for n in src.ict)
        if name.startswith("eyeLook"):
            side = "left" if name.endswith("Left") else "right"
            idx, c = anat.eyeball[side], eye_centres[side]
            targets[i, idx] = (neutral[idx] - c) @ (gaze_rotation(name) - np.eye(3)).T
        if name in arkit.JAW_SHAPES:
            targets[i, anat.jaw_vertices] = _jaw_offsets(model, anat, neutral, pivot, name)
    lid_scale = {}
    for side, name in (("left", "eyeBlinkLeft"), ("right", "eyeBlinkRight")):
        i = arkit.ARKIT_NAMES.index(name)
        targets[i], lid_scale[side], _ = close_lids(anat, neutral, targets[i], side,
                                                    part_triangles(model, [f"eyeball_{side}"]))
    jaw_open = targets[arkit.ARKIT_NAMES.index("jawOpen")]
    i = arkit.ARKIT_NAMES.index("mouthClose")
    targets[i], lid_scale["mouth"], _ = close_lips(anat, neutral, jaw_open, targets[i], part_triangles(model, ["face"]))
    targets[arkit.ARKIT_NAMES.index("tongueOut"), anat.tongue] = _tongue_out(anat, neutral, jaw_open)
    return Rig(targets=targets.astype(np.float32), method=method, eye_centres=eye_centres, jaw_pivot=pivot,
               jaw_pivot_source=pivot_source,
               gaze_deg=dict(arkit.GAZE_DEG), lid_scale=lid_scale, table=table, notes=notes)
