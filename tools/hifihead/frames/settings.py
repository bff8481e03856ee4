"""Tunables of ``select-frames`` (the ``select_frames:`` section of config.yaml).

The defaults here are the defaults of ``data_schema/config.schema.json`` and config.yaml;
``Settings.from_mapping`` takes that section (any subset of keys) and rejects unknown keys.
Angles in degrees in the ground-truth convention (yaw > 0: the subject turns to their left;
pitch > 0: chin up); lengths in metres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..errors import InputError


@dataclass(frozen=True)
class Group:
    """A pose group: its centre pose and the window (inclusive) a frame's rough pose must be in."""

    name: str
    yaw: float
    pitch: float
    yaw_range: tuple[float, float]
    pitch_range: tuple[float, float]

    def contains(self, yaw: float, pitch: float, margin: float = 0.0) -> bool:
        return (self.yaw_range[0] + margin <= yaw <= self.yaw_range[1] - margin
                and self.pitch_range[0] + margin <= pitch <= self.pitch_range[1] - margin)

    def distance(self, yaw: float, pitch: float) -> float:
        return float(((yaw - self.yaw) ** 2 + (pitch - self.pitch) ** 2) ** 0.5)


DEFAULT_GROUPS = (
    Group("front", 0.0, 0.0, (-10.0, 10.0), (-10.0, 10.0)),
    Group("left", 30.0, 0.0, (15.0, 50.0), (-12.0, 12.0)),
    Group("right", -30.0, 0.0, (-50.0, -15.0), (-12.0, 12.0)),
    # the rough pitch of a chin-up view reads low (about 0.7-0.8 of the true angle on
    # simulated heads), so the up window starts low
    Group("up", 0.0, 18.0, (-12.0, 12.0), (8.0, 40.0)),
)


@dataclass(frozen=True)
class Screening:
    max_abs_yaw: float = 70.0
    max_abs_pitch: float = 50.0
    max_abs_roll: float = 35.0
    max_reprojection: float = 0.08        # median PnP residual / face size (landmark box diagonal)
    eye_open_min: float = 0.15            # openness (lid gap / eye width) of the nearer eye
    eye_open_relative: float = 0.85       # ... and (video) at least this times that of frames in similar poses
    eye_reference_deg: float = 10.0       # ... those within this many degrees (yaw, pitch)
    mouth_open_max: float = 0.18          # inner-lip gap / mouth width
    face_size_range: tuple[float, float] = (0.5, 2.0)   # box area / the capture's median (video)
    keep_per_group: int = 20              # frames nearest the group centre kept (paper: 10-30)
    window_margin_deg: float = 5.0        # video: a frame joins a group only this far inside its window
                                          # (rough poses against a mean face are off by a few degrees)
    stills_front_slack_deg: float = 5.0   # stills: the front still may be this far outside the front window


@dataclass(frozen=True)
class Depth:
    # the paper keeps 0.4-1 m, its code 0.1-1 m; real TrueDepth portraits here put the face at
    # 0.30-0.39 m, which 0.4 m would discard whole
    range_m: tuple[float, float] = (0.2, 1.0)
    bilateral_diameter: int = 5
    bilateral_sigma_m: float = 0.01       # range kernel
    bilateral_sigma_px: float = 2.0       # spatial kernel
    edge_jump_m: float = 0.02             # a pixel this far behind its nearest neighbour is a flying pixel
    fill_radius_px: int = 3               # holes filled only when enclosed within this radius
    fill_max_spread_m: float = 0.01       # ... and the surrounding depths agree this well


@dataclass(frozen=True)
class Fusion:
    """Temporal depth fusion of each selected view with its neighbours in time (video only;
    ``fusion.py``)."""
    frames: int = 2                       # neighbours on either side; 0 = off
    gate_m: float = 0.0015                # samples this far from the pixel's median drop out
    icp_max_distance_m: float = 0.004     # registration of a neighbour onto the view
    min_fitness: float = 0.5              # ... used when this share of the face points fits
    max_rmse_m: float = 0.0015            # ... this closely
    max_motion_deg: float = 10.0          # ... and the head turned at most this much
    max_motion_m: float = 0.03            # ... and the face's centre moved at most this far
    max_spread_m: float = 0.01            # no interpolation across depth edges larger than this
    bilateral: bool = True                # fuse bilateral-filtered frames; False: unfiltered ones (the mean replaces the filter's blur)


@dataclass(frozen=True)
class Selection:
    blur_sigma_px: float = 1.0            # Gaussian of the LoG, on the face crop
    blur_crop_px: int = 192               # face crop resampled to this width before scoring
    blur_relative_min: float = 0.6        # below this times the group median: "blurred" (video)
    sharpness_tolerance: float = 0.1      # scores within 10 % of the sharpest count as equal: nearest the centre wins
    ransac_iterations: int = 200
    ransac_sample: int = 4
    ransac_threshold_m: float = 0.006
    min_inliers: int = 12
    min_inlier_fraction: float = 0.6
    max_inlier_drop: float = 0.08         # video: also non-rigid when this far below the group's median fraction
    jaw_relative_max: float = 1.03        # video: mouth open when chin-to-nose-bridge (3D) exceeds the group median by this factor
    min_landmarks_3d: int = 15            # lifted rigid landmarks a frame needs
    refined_window_margin_deg: float = 2.5  # video: the pose via the front frame must be this far inside the window
    visibility_min_cos: float = 0.3       # a landmark counts as visible when its surface faces the camera this much
    icp: bool = True                      # refine the relative pose by ICP on the face's depth
    icp_max_distance_m: float = 0.004
    seed: int = 0


@dataclass(frozen=True)
class Settings:
    groups: tuple[Group, ...] = DEFAULT_GROUPS
    screening: Screening = field(default_factory=Screening)
    depth: Depth = field(default_factory=Depth)
    selection: Selection = field(default_factory=Selection)
    fusion: Fusion = field(default_factory=Fusion)
    detector: str = "mediapipe"
    tracking: bool = True                 # video captures: let MediaPipe track between frames
    workers: int = 2                      # landmark detection processes
    landmark_stride: int = 3              # video: landmarks on every n-th frame first, then around the candidates; 1: all

    def group(self, name: str) -> Group | None:
        return next((g for g in self.groups if g.name == name), None)

    @classmethod
    def from_mapping(cls, data: dict[str, Any] | None, source: str = "select_frames settings") -> "Settings":
        data = dict(data or {})
        kw: dict[str, Any] = {}
        sub = {"screening": Screening, "depth": Depth, "selection": Selection, "fusion": Fusion}
        for key, value in data.items():
            if key == "groups":
                kw["groups"] = tuple(_group(name, g, source) for name, g in value.items())
                if not any(g.name == "front" for g in kw["groups"]):
                    raise InputError(source, "groups must include 'front'")
            elif key in sub:
                kw[key] = _dataclass(sub[key], value, f"{source}: {key}")
            elif key in ("detector", "tracking", "workers", "landmark_stride"):
                kw[key] = value
            else:
                raise InputError(source, f"unknown key {key!r}")
        return cls(**kw)

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["groups"] = {g.name: {"yaw": g.yaw, "pitch": g.pitch, "yaw_range": list(g.yaw_range),
                                  "pitch_range": list(g.pitch_range)} for g in self.groups}
        return out


def _group(name: str, g: dict[str, Any], source: str) -> Group:
    unknown = set(g) - {"yaw", "pitch", "yaw_range", "pitch_range"}
    if unknown:
        raise InputError(source, f"group {name}: unknown keys {sorted(unknown)}")
    try:
        grp = Group(name, float(g["yaw"]), float(g["pitch"]), tuple(map(float, g["yaw_range"])),
                    tuple(map(float, g["pitch_range"])))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(source, f"group {name}: needs yaw, pitch, yaw_range [lo, hi], pitch_range [lo, hi] ({e})") from None
    if not grp.contains(grp.yaw, grp.pitch):
        raise InputError(source, f"group {name}: its centre is outside its window")
    return grp


def _dataclass(cls, value: dict[str, Any], source: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(value) - set(names)
    if unknown:
        raise InputError(source, f"unknown keys {sorted(unknown)}")
    kw = {}
    for k, v in value.items():
        default = getattr(cls(), k)
        kw[k] = tuple(v) if isinstance(default, tuple) else type(default)(v)
    return cls(**kw)
