"""Coarse screening: rough pose, eye / mouth openness and face size per frame; pose groups.

Reasons a frame is dropped (``FrameInfo.reasons``, in the report):

- ``no_face``: the detector found no face;
- ``pose_invalid``: PnP failed or its median residual exceeds ``max_reprojection`` x face size;
- ``pose_extreme``: |yaw|, |pitch| or |roll| beyond the limits;
- ``eyes_closed``: the nearer eye's openness (lid gap over the eye's width, the width taken
  from the mean face projected with the rough pose, so that turning does not change it) is
  under ``eye_open_min`` or (video) under ``eye_open_relative`` x the 75th percentile of the
  frames within ``eye_reference_deg`` of its rough pose (a blink is a dip among neighbours);
- ``mouth_open``: inner-lip gap over mouth width (measured the same way) above
  ``mouth_open_max``;
- ``face_size``: (video) the landmark box area is outside ``face_size_range`` x the capture's
  median;
- ``no_group``: the rough pose lies in no group's window (for video, shrunk by
  ``window_margin_deg`` on every side, so that a frame whose rough pose is a few degrees off
  still lies in the window; for stills, see ``_assign_stills``);
- ``not_kept``: in a group, but not among its ``keep_per_group`` frames nearest the centre
  (not a defect: the frame is simply not needed);
- ``skipped``: (video, ``landmark_stride`` > 1) no landmarks were run on the frame: the coarse
  pass over every stride-th frame put no candidate near it (``around_candidates``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..capture.camera import Intrinsics
from .landmarks import Landmarks, Scheme, openness
from .pose import FAILED, RoughPose, estimate_pose
from .settings import Settings

DEFECTS = ("no_face", "pose_invalid", "pose_extreme", "eyes_closed", "mouth_open", "face_size")


@dataclass
class FrameInfo:
    index: int
    landmarks: Landmarks | None = None
    pose: RoughPose = field(default_factory=lambda: FAILED)
    eye: float = float("nan")        # openness of the nearer eye
    mouth: float = float("nan")
    box_area: float = float("nan")   # px^2 of the landmark box (upright image)
    face_size: float = float("nan")  # box area / the capture's median
    sharpness: float = float("nan")
    group: str | None = None
    reasons: list[str] = field(default_factory=list)
    kept: bool = False               # a candidate of its group after screening
    extra: dict = field(default_factory=dict)
    detected: bool = True            # the landmark detector ran on the frame (landmark_stride)

    @property
    def usable(self) -> bool:
        return not self.reasons


def rough_poses(frames: list[FrameInfo], scheme: Scheme, K_upright: dict[int, Intrinsics]) -> None:
    """PnP pose, openness and box size of every frame with landmarks."""
    for f in frames:
        if f.landmarks is None:
            continue
        pts = f.landmarks.points
        K = K_upright[f.index]
        f.pose = estimate_pose(pts, scheme.to_model, K, use=scheme.pose)
        ref = None
        if f.pose.ok:
            X = scheme.to_model @ f.pose.R.T + f.pose.t
            ref = K.project(X) if (X[:, 2] > 0).all() else None
        o = openness(scheme, pts, ref)
        f.eye, f.mouth = o["eye"], o["mouth"]
        x0, y0, x1, y1 = f.landmarks.bbox()
        f.box_area = float((x1 - x0) * (y1 - y0))


def screen(frames: list[FrameInfo], settings: Settings, video: bool) -> None:
    """Fill ``reasons``, ``group`` and ``kept`` of every frame (see the module docstring)."""
    s = settings.screening
    faces = [f for f in frames if f.landmarks is not None]
    med_area = float(np.median([f.box_area for f in faces])) if faces else float("nan")
    relative = video and len(faces) >= 10
    eye_ref = _eye_reference(faces, s.eye_reference_deg) if relative else {}
    for f in frames:
        if f.landmarks is None:
            f.reasons.append("no_face" if f.detected else "skipped")
            continue
        f.face_size = f.box_area / med_area if med_area > 0 else float("nan")
        diag = float(np.sqrt(2 * max(f.box_area, 1.0)))
        if not f.pose.ok or f.pose.residual_px > s.max_reprojection * diag:
            f.reasons.append("pose_invalid")
        elif abs(f.pose.yaw) > s.max_abs_yaw or abs(f.pose.pitch) > s.max_abs_pitch or abs(f.pose.roll) > s.max_abs_roll:
            f.reasons.append("pose_extreme")
        if f.eye < s.eye_open_min or (relative and f.eye < s.eye_open_relative * eye_ref.get(f.index, np.inf)):
            f.reasons.append("eyes_closed")
        if f.mouth > s.mouth_open_max:
            f.reasons.append("mouth_open")
        if relative and not (s.face_size_range[0] <= f.face_size <= s.face_size_range[1]):
            f.reasons.append("face_size")
    if video:
        for f in frames:
            if not f.reasons:
                _assign(f, f.pose.yaw, f.pose.pitch, settings, s.window_margin_deg)
        _fill_empty_groups(frames, settings, s.window_margin_deg)
    else:
        _assign_stills([f for f in frames if not f.reasons], settings)
    for g in settings.groups:
        members = sorted((f for f in frames if f.group == g.name and not f.reasons),
                         key=lambda f: g.distance(f.pose.yaw, f.pose.pitch))
        for k, f in enumerate(members):
            if video and k >= s.keep_per_group:
                f.reasons.append("not_kept")
            else:
                f.kept = True


def around_candidates(frames: list[FrameInfo], settings: Settings, stride: int, n_frames: int) -> list[int]:
    """The frames to detect after a coarse pass over every ``stride``-th frame (screened, the
    others not detected): per group the ``ceil(keep_per_group / stride) + 1`` usable coarse
    frames nearest its centre, each with the frames nearer to it than to any other coarse
    frame, so that the group again gets about ``keep_per_group`` candidates near its centre."""
    per = -(-settings.screening.keep_per_group // stride) + 1
    out: set[int] = set()
    for g in settings.groups:
        members = sorted((f for f in frames if f.group == g.name and not f.reasons),
                         key=lambda f: g.distance(f.pose.yaw, f.pose.pitch))
        for f in members[:per]:
            lo = f.index - stride // 2
            out.update(range(max(0, lo), min(n_frames, lo + stride)))
    return sorted(out)


def _eye_reference(faces: list[FrameInfo], radius: float) -> dict[int, float]:
    """Per frame, the 75th percentile of the eye openness of the frames whose rough pose is
    within ``radius`` degrees (at least 5 of them, else the whole capture's): the detector
    reads turned eyes a little differently, and a blink is a short dip among its neighbours."""
    ok = [f for f in faces if f.pose.ok and np.isfinite(f.eye)]
    if not ok:
        return {}
    ang = np.array([(f.pose.yaw, f.pose.pitch) for f in ok])
    eye = np.array([f.eye for f in ok])
    near = np.linalg.norm(ang[:, None] - ang[None], axis=2) <= radius
    overall = float(np.percentile(eye, 75))
    out = {}
    for k, f in enumerate(ok):
        sel = eye[near[k]]
        out[f.index] = float(np.percentile(sel, 75)) if len(sel) >= 5 else overall
    return out


def _assign(f: FrameInfo, yaw: float, pitch: float, settings: Settings, margin: float) -> None:
    inside = [g for g in settings.groups if g.contains(yaw, pitch, margin)]
    if not inside:
        f.reasons.append("no_group")
        return
    f.group = min(inside, key=lambda g: g.distance(yaw, pitch)).name


def _fill_empty_groups(frames: list[FrameInfo], settings: Settings, margin: float) -> None:
    """A group that got no frame takes candidates from its window widened step by step (to
    the window itself, then ``margin`` beyond it). The rough PnP pose reads large angles short
    on faces unlike the model's mean (about 0.6 of a 20 degree chin-up on the ffhq-uv head),
    and selection re-checks every pick with the accurate pose through the front frame."""
    for widened in (0.0, -margin):
        for g in settings.groups:
            if any(f.group == g.name for f in frames if not f.reasons):
                continue
            for f in frames:
                if f.reasons == ["no_group"] and g.contains(f.pose.yaw, f.pose.pitch, widened):
                    f.reasons.clear()
                    f.group = g.name


def _assign_stills(stills: list[FrameInfo], settings: Settings) -> None:
    """Stills: the still nearest the front centre is the front when it lies within the front
    window widened by ``stills_front_slack_deg`` (people hold the phone below the face, so a
    frontal selfie often reads a little chin-up); the others are grouped by their pose
    relative to the front still, as the reference implementation's four-frame mode does."""
    front = settings.group("front")
    slack = settings.screening.stills_front_slack_deg
    best = min(stills, key=lambda f: front.distance(f.pose.yaw, f.pose.pitch), default=None)
    if best is None or not front.contains(best.pose.yaw, best.pose.pitch, -slack):
        for f in stills:
            _assign(f, f.pose.yaw, f.pose.pitch, settings, 0.0)
            if f.group == "front":
                f.group = None
                f.reasons.append("no_group")
        return
    best.group = "front"
    others = [g for g in settings.groups if g.name != "front"]
    for f in stills:
        if f is best:
            continue
        dy, dp = f.pose.yaw - best.pose.yaw + front.yaw, f.pose.pitch - best.pose.pitch + front.pitch
        inside = [g for g in others if g.contains(dy, dp)]
        if not inside:
            f.reasons.append("no_group")
            continue
        f.group = min(inside, key=lambda g: g.distance(dy, dp)).name
