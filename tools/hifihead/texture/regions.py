"""The 8 sub-regions of the face UV tile by kind of detail (the paper's regional bases).

Regions are derived per texel from the model's mean shape and landmarks with the anatomy
weights the synthetic skin model paints with (``synth.anatomy``), so a region holds one kind
of detail: brow hairs, thin lid skin, nose pores, lip wrinkles, cheek pores, forehead lines,
stubble, the rest. Labels are made at the low resolution and repeated 4x4 (hi / lo) for the
high one, so every high texel's region is its low parent's.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..model.package import MorphableModel
from ..render.uv import nearest_inside, uv_rasterize

NAMES = ("brows", "eyes", "nose", "lips", "cheeks", "forehead", "beard", "rest")
OUTSIDE = 255                    # label of texels no face triangle covers
# preview colours (sRGB) of regions.png, in NAMES order
COLOURS = np.array([[140, 80, 30], [60, 120, 230], [240, 200, 40], [220, 40, 60],
                    [250, 150, 120], [120, 200, 120], [150, 90, 200], [150, 150, 150]], np.uint8)


def region_labels(model: MorphableModel, resolution: int) -> np.ndarray:
    """(R, R) uint8 region index into NAMES per texel of the face tile, OUTSIDE off the charts.

    Priority where anatomy weights overlap: lips > brows > eyes > nose > beard > forehead >
    cheeks > rest; brows are the band within 9 mm of the brow-landmark spline (where the
    population draws its hairs); the front of the face (medial of the jaw's top landmarks and
    in front of them) left over is forehead above the eyes, cheeks down to the chin.
    """
    from ..synth import anatomy
    from ..synth.face_uv import build_face_uv

    space = build_face_uv(model, resolution)
    inside = space.inside
    s = space.px_per_mm
    lips = cv2.dilate((anatomy.lips(space) > 0.5).astype(np.uint8),
                      cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * round(1.5 * s) + 1,) * 2)) > 0
    brows = np.zeros(inside.shape, np.uint8)
    for side in (anatomy.RIGHT, anatomy.LEFT):
        curve = anatomy.catmull_rom(space.landmarks_px[anatomy.BROW[side]], 32)
        # a little beyond both ends: hairs start medial of the head landmark and trail outward
        ext = np.concatenate([curve[:1] + (curve[0] - curve[6]) * 0.6, curve, curve[-1:] + (curve[-1] - curve[-7]) * 0.6])
        cv2.polylines(brows, [np.round(ext * 16).astype(np.int32)], False, 1, max(1, round(18 * s)), cv2.LINE_8, shift=4)
    p, lm = space.position, space.landmarks_mm
    front = (np.abs(p[..., 0]) < abs(lm[0, 0]) - 3.0) & (p[..., 2] > lm[0, 2] - 5.0)
    eye_level = lm[36:48, 1].mean()
    layers = [  # (region, mask) in priority order
        ("lips", lips),
        ("brows", brows > 0),
        ("eyes", anatomy.eyelids(space) > 0.2),
        ("nose", space.regions["nose"] > 0.5),
        ("beard", anatomy.beard(space, anatomy.lips(space)) > 0.4),
        ("forehead", (anatomy.forehead(space) > 0.3) | (front & (p[..., 1] > eye_level + 3.0))),
        ("cheeks", front & (p[..., 1] > lm[8, 1])),
        ("rest", np.ones(inside.shape, bool)),
    ]
    labels = np.full(inside.shape, OUTSIDE, np.uint8)
    free = inside.copy()
    for name, mask in layers:
        take = free & mask
        labels[take] = NAMES.index(name)
        free &= ~take
    return labels


def face_inside(model: MorphableModel, resolution: int) -> np.ndarray:
    """(R, R) bool: texels of the face tile covered by a face triangle."""
    tris = model.face_triangles()
    tid, _ = uv_rasterize(model.uv, model.triangle_uv[tris], resolution, 0)
    return tid >= 0


def upsample_labels(labels_lo: np.ndarray, inside_hi: np.ndarray) -> np.ndarray:
    """High-resolution labels (H, H): each texel takes its low parent's region (the low map
    padded to its nearest chart texel first, so chart borders that differ by a texel between
    the resolutions still get a region); OUTSIDE where ``inside_hi`` is False."""
    f = inside_hi.shape[0] // labels_lo.shape[0]
    rows, cols = nearest_inside(labels_lo != OUTSIDE)
    padded = labels_lo[rows, cols]
    hi = np.repeat(np.repeat(padded, f, axis=0), f, axis=1)
    return np.where(inside_hi, hi, OUTSIDE).astype(np.uint8)


def preview(labels: np.ndarray) -> np.ndarray:
    """(R, R, 3) uint8 sRGB picture of the labels (black off the charts)."""
    out = np.zeros(labels.shape + (3,), np.uint8)
    ok = labels != OUTSIDE
    out[ok] = COLOURS[labels[ok]]
    return out
