"""The paper's acquisition protocol as a head trajectory, plus blinks and mouth openings.

The user holds the phone at arm's length and turns the head left, right, chin up and back to
the middle, in under 10 s. Angles follow the ground-truth convention of
``data_schema/capture-truth.v1.schema.json``: yaw > 0 turns the subject to their left, pitch > 0
lifts the chin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Protocol:
    """Timing and extent of the head turns; defaults give 240 frames in 8 s."""

    n_frames: int = 240
    fps: float = 30.0
    yaw_deg: float = 40.0          # extreme left / right turn
    pitch_deg: float = 25.0        # chin-up extreme
    distance_m: float = 0.45       # camera to face
    distance_sway_m: float = 0.03  # the arm drifts in and out
    roll_jitter_deg: float = 2.0
    blinks: int = 2                # eye blinks, ~5 frames each
    mouth_openings: int = 1        # brief jaw openings, ~8 frames each


# Keyframes (fraction of the capture, yaw, pitch): middle -> left -> middle -> right -> middle
# -> up -> middle, with short holds at each extreme so frame selection has candidates.
_KEYS = [(0.00, 0, 0), (0.08, 0, 0), (0.22, 1, 0), (0.28, 1, 0), (0.42, 0, 0), (0.56, -1, 0),
         (0.62, -1, 0), (0.74, 0, 0), (0.84, 0, 1), (0.90, 0, 1), (1.00, 0, 0)]


def head_angles(protocol: Protocol, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-frame yaw, pitch, roll (degrees), distance (m) and timestamp (s), each (T,)."""
    t = np.arange(protocol.n_frames) / protocol.fps
    s = t / t[-1] if protocol.n_frames > 1 else t
    keys = np.array(_KEYS, float)
    # per-capture variation of how far the person turns
    yaw_l, yaw_r = protocol.yaw_deg * rng.uniform(0.85, 1.1, 2)
    pitch_u = protocol.pitch_deg * rng.uniform(0.85, 1.1)
    yaw_key = np.where(keys[:, 1] > 0, yaw_l, -yaw_r) * np.abs(keys[:, 1])
    pitch_key = pitch_u * keys[:, 2]
    yaw = _smooth_interp(s, keys[:, 0], yaw_key)
    pitch = _smooth_interp(s, keys[:, 0], pitch_key)
    # small natural wobble: a bit of pitch while turning, yaw while nodding, and roll
    phase = rng.uniform(0, 2 * np.pi, 3)
    yaw += 1.5 * np.sin(2 * np.pi * 0.4 * t + phase[0])
    pitch += 1.5 * np.sin(2 * np.pi * 0.3 * t + phase[1])
    roll = protocol.roll_jitter_deg * np.sin(2 * np.pi * 0.25 * t + phase[2])
    distance = protocol.distance_m + protocol.distance_sway_m * np.sin(2 * np.pi * 0.15 * t + rng.uniform(0, 6.3))
    return {"timestamp": t, "yaw": yaw, "pitch": pitch, "roll": roll, "distance": distance}


def _smooth_interp(s: np.ndarray, ks: np.ndarray, kv: np.ndarray) -> np.ndarray:
    """Piecewise cosine (ease-in-out) interpolation through keyframes."""
    i = np.clip(np.searchsorted(ks, s, side="right") - 1, 0, len(ks) - 2)
    u = np.clip((s - ks[i]) / (ks[i + 1] - ks[i]), 0, 1)
    w = 0.5 - 0.5 * np.cos(np.pi * u)
    return kv[i] * (1 - w) + kv[i + 1] * w


def expression_events(protocol: Protocol, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-frame weights (T,) of eye blinks (``eyeBlink``) and jaw opening (``jawOpen``).

    Events avoid the first and last 10% of the capture and do not overlap.
    """
    n = protocol.n_frames
    blink = np.zeros(n)
    jaw = np.zeros(n)
    busy = np.zeros(n, bool)
    for weights, count, length, peak in ((blink, protocol.blinks, 5, 1.0), (jaw, protocol.mouth_openings, 8, 0.6)):
        for _ in range(count):
            for _attempt in range(50):
                start = int(rng.integers(int(0.1 * n), max(int(0.9 * n) - length, int(0.1 * n) + 1)))
                # short captures: an event must fit inside them
                if start + length <= n and not busy[max(0, start - 3):start + length + 3].any():
                    break
            else:
                continue
            profile = np.sin(np.linspace(0, np.pi, length + 2)[1:-1])  # rise and fall
            weights[start:start + length] = peak * np.clip(profile * 1.6, 0, 1)
            busy[start:start + length] = True
    return {"eyeBlink": blink, "jawOpen": jaw}


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Head rotation (3, 3) in model coordinates (x left, y up, z out of the face).

    yaw about +y turns the face towards +x (the subject's left); pitch > 0 lifts the chin (face
    towards +y); roll about +z.
    """
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    # chin up: the face normal (0, 0, 1) must move towards +y, i.e. rotate about x by -pitch
    return ry @ rx.T @ rz


# Model frame (y up, z out of the face) -> camera frame (y down, z into the scene), for a
# face looking straight into the camera.
MODEL_TO_CAMERA_FRONTAL = np.diag([1.0, -1.0, -1.0])


def model_to_camera(yaw_deg: float, pitch_deg: float, roll_deg: float, distance_m: float,
                    pivot: np.ndarray, face_point: np.ndarray) -> np.ndarray:
    """4x4 model -> camera transform: the head turns about ``pivot`` (model coordinates) and
    the frontal ``face_point`` sits ``distance_m`` in front of the camera on its axis."""
    R = MODEL_TO_CAMERA_FRONTAL @ rotation(yaw_deg, pitch_deg, roll_deg)
    # place the pivot so that, in the frontal pose, face_point is at (0, 0, distance)
    pivot_cam = np.array([0.0, 0.0, distance_m]) - MODEL_TO_CAMERA_FRONTAL @ (face_point - pivot)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = pivot_cam - R @ pivot
    return T


def angles_from_rotation(model_to_camera_R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of ``rotation`` composed with the frontal flip: (yaw, pitch, roll) in degrees."""
    R = MODEL_TO_CAMERA_FRONTAL.T @ model_to_camera_R
    # R = Ry(y) Rx(-p) Rz(r): row 1 = (cos p sin r, cos p cos r, sin p), column 2 = (cos p sin y, sin p, cos p cos y)
    pitch = np.degrees(np.arcsin(np.clip(R[1, 2], -1, 1)))
    yaw = np.degrees(np.arctan2(R[0, 2], R[2, 2]))
    roll = np.degrees(np.arctan2(R[1, 0], R[1, 1]))
    return float(yaw), float(pitch), float(roll)
