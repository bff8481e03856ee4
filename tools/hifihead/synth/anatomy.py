"""Where things are on the face, as soft texel weights (R, R) in [0, 1] of the face UV tile.

Every weight is a function of the mean-shape position baked per texel (millimetres, model
coordinates: x to the subject's left, y up, z out of the face) and of the Multi-PIE landmarks,
so it is anatomical rather than drawn in UV; only the lip outline is filled in pixel space
from its landmarks. The weights are the same for every subject (they are cached per FaceUV);
subjects differ through the amplitudes the skin model gives them.
"""

from __future__ import annotations

import cv2
import numpy as np

from .face_uv import FaceUV

RIGHT, LEFT = "right", "left"
# Multi-PIE 68 indices
BROW = {RIGHT: [21, 20, 19, 18, 17], LEFT: [22, 23, 24, 25, 26]}       # inner -> outer
EYE = {RIGHT: list(range(36, 42)), LEFT: list(range(42, 48))}
OUTER_CANTHUS = {RIGHT: 36, LEFT: 45}
LOWER_LID = {RIGHT: [40, 41], LEFT: [46, 47]}
OUTER_LIP = list(range(48, 60))
MOUTH_CORNER = {RIGHT: 48, LEFT: 54}
NOSE_WING = {RIGHT: 31, LEFT: 35}
JAW_TOP = {RIGHT: 0, LEFT: 16}


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """0 below edge0, 1 above edge1 (or the reverse when edge0 > edge1), C1 in between."""
    t = np.clip((x - edge0) / (edge1 - edge0), 0, 1)
    return (t * t * (3 - 2 * t)).astype(np.float32)


def catmull_rom(points: np.ndarray, samples_per_segment: int = 16, closed: bool = False) -> np.ndarray:
    """Densify a polyline (P, D) with a Catmull-Rom spline through its points."""
    p = np.asarray(points, np.float64)
    if closed:
        ext = np.concatenate([p[-1:], p, p[:2]])
    else:
        ext = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
    t = np.linspace(0, 1, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1], ext[i], ext[i + 1], ext[i + 2]
        out.append(0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3))
    if not closed:
        out.append(p[-1:])
    return np.concatenate(out)


def blob(space: FaceUV, centre_mm: np.ndarray, sigma_mm, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Gaussian weight of the 3D distance to ``centre_mm``; ``scale`` stretches the axes
    (x, y, z) so that an elongated blob has sigma * scale along each."""
    out = np.zeros(space.inside.shape, np.float32)
    win = space.window(centre_mm, 4.0 * sigma_mm * max(scale))          # exp(-8): nothing beyond
    d = (space.position[win] - np.asarray(centre_mm, np.float32)) / (np.float32(sigma_mm) * np.asarray(scale, np.float32))
    out[win] = np.exp(-0.5 * (d * d).sum(axis=-1))
    return out


def on_skin(space: FaceUV, point_mm: np.ndarray) -> np.ndarray:
    """The texel position (3,) mm nearest to a point: snaps a landmark average to the skin."""
    p = space.position[::4, ::4][space.inside[::4, ::4]]
    return p[np.argmin(((p - point_mm) ** 2).sum(axis=1))].astype(np.float64)


def lips(space: FaceUV, blur_mm: float = 0.5) -> np.ndarray:
    """The vermilion: inside the spline through the outer lip landmarks, softened."""
    outline = catmull_rom(space.landmarks_px[OUTER_LIP], 24, closed=True)
    mask = np.zeros(space.inside.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(outline * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    sigma = blur_mm * space.px_per_mm
    out = mask.astype(np.float32) / 255
    return cv2.GaussianBlur(out, (0, 0), sigma) if sigma > 0.3 else out


def cheek_centre(space: FaceUV, side: str) -> np.ndarray:
    """The apple of the cheek (3,) mm: below the lower lid, lateral to the nose wing."""
    lm = space.landmarks_mm
    idx = LOWER_LID[side] + [NOSE_WING[side], OUTER_CANTHUS[side]]
    c = lm[idx].mean(axis=0)
    c[1] -= 14.0
    c[0] *= 1.15
    return on_skin(space, c)


def under_eye(space: FaceUV, side: str) -> np.ndarray:
    """The tear trough / lower-lid crescent below the eye."""
    lm = space.landmarks_mm
    c = lm[LOWER_LID[side]].mean(axis=0) + np.array([0.0, -5.0, 0.0])
    return blob(space, on_skin(space, c), 5.0, (2.2, 1.0, 2.0))


def brow_line_y(space: FaceUV) -> np.ndarray:
    """Height (R, R) mm of the brow landmarks' curve at each texel's x (interpolated)."""
    lm = space.landmarks_mm
    idx = BROW[RIGHT][::-1] + BROW[LEFT]
    return np.interp(space.position[..., 0], lm[idx, 0], lm[idx, 1]).astype(np.float32)


def forehead(space: FaceUV) -> np.ndarray:
    """Above the brows, in front of the temples, fading out towards the top of the chart."""
    p = space.position
    lm = space.landmarks_mm
    above = smoothstep(4.0, 12.0, p[..., 1] - brow_line_y(space))
    half_width = abs(lm[17, 0]) + 5.0
    across = smoothstep(half_width, half_width - 15.0, np.abs(p[..., 0]))
    front = smoothstep(lm[17, 2] - 25.0, lm[17, 2] - 5.0, p[..., 2])
    return above * across * front * smoothstep(3.0, 20.0, space.border_mm)


def ears(space: FaceUV) -> np.ndarray:
    """The ears: lateral of the jaw's top landmarks and behind them."""
    p = space.position
    lm = space.landmarks_mm
    lateral = smoothstep(abs(lm[0, 0]) - 2.0, abs(lm[0, 0]) + 4.0, np.abs(p[..., 0]))
    behind = smoothstep(lm[0, 2] + 10.0, lm[0, 2] - 5.0, p[..., 2])
    y = p[..., 1] - lm[0, 1]
    height = smoothstep(-45.0, -30.0, y) * smoothstep(40.0, 25.0, y)
    return lateral * behind * height


def beard(space: FaceUV, lip_weight: np.ndarray) -> np.ndarray:
    """Where stubble grows: cheeks below a line from the sideburn to the mouth corner,
    the upper lip, chin, jaw and the front of the neck; not on the lips."""
    p = space.position
    lm = space.landmarks_mm
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ax = np.abs(x)
    # upper edge: sideburn height at the ear, down to the nose wing's level near the mouth
    top = np.interp(ax, [0.0, abs(lm[48, 0]) + 3.0, abs(lm[2, 0]), abs(lm[0, 0])],
                    [lm[33, 1] - 3.0, lm[33, 1] - 6.0, lm[31, 1] - 2.0, lm[0, 1] + 5.0]).astype(np.float32)
    below_line = smoothstep(6.0, -6.0, y - top)                      # a soft, not a shaved, edge
    # not behind the ears nor onto the back of the neck
    front = smoothstep(lm[0, 2] - 20.0, lm[0, 2] - 5.0, z)
    neck = smoothstep(lm[8, 1] - 45.0, lm[8, 1] - 25.0, y)
    return below_line * front * neck * (1 - np.clip(lip_weight * 1.6, 0, 1)) * smoothstep(4.0, 18.0, space.border_mm)


def nose_tip_and_wings(space: FaceUV) -> np.ndarray:
    """Where a nose reddens: the tip and the alar wings (smooth 3D blobs)."""
    lm = space.landmarks_mm
    w = blob(space, on_skin(space, lm[30] + np.array([0.0, -3.0, 0.0])), 7.0, (1.3, 1.2, 1.0))
    for side, sign in ((RIGHT, -1.0), (LEFT, 1.0)):
        wing = lm[NOSE_WING[side]] + np.array([sign * 4.0, 2.0, -3.0])
        w = np.maximum(w, 0.8 * blob(space, on_skin(space, wing), 5.0))
    return w


def nose_bridge_and_cheeks(space: FaceUV) -> np.ndarray:
    """Sun-exposed skin where freckles gather: nose, upper cheeks, a little forehead."""
    lm = space.landmarks_mm
    w = blob(space, on_skin(space, lm[29]), 12.0, (1.3, 1.4, 1.0))
    for side in (RIGHT, LEFT):
        w = np.maximum(w, blob(space, cheek_centre(space, side) + np.array([0.0, 6.0, 0.0]), 16.0, (1.2, 0.8, 1.2)))
    return np.maximum(w, 0.5 * forehead(space))


def eyelids(space: FaceUV) -> np.ndarray:
    """Thin skin around the eye openings (within ~8 mm of the eye landmarks)."""
    lm = space.landmarks_mm
    w = np.zeros(space.inside.shape, np.float32)
    for side in (RIGHT, LEFT):
        c = lm[EYE[side]].mean(axis=0)
        w = np.maximum(w, blob(space, c, 7.0, (1.8, 1.0, 1.5)))
    return w
