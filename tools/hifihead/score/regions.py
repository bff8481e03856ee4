"""Face regions for per-region scores, defined from the 68 Multi-PIE landmarks alone.

In the spirit of REALY (regions cut by landmark-bounded shapes on a face-aligned frame), but
so that the regions partition the scored face: every face point gets exactly one label.

Face-aligned frame (from the landmarks, so any GT frame works): origin at the midpoint of the
two eye centres (means of landmarks 36-41 and 42-47); x from the subject's right eye centre to
the left one; y up, from the mouth centre (mean of 48-59) towards the eye midpoint,
orthogonalised against x; z = x cross y, out of the face. Points are classified by their
frontal projection (x, y) with these rules, first match wins:

1. eyes      within 5 mm of the convex hull of one side's brow + eye landmarks
             (17-21 with 36-41, or 22-26 with 42-47)
2. nose      within 5 mm of the convex hull of 27-35 (bridge, tip, nostrils) and the inner
             eye corners 39, 42 (so the sides of the nose and the alar wings are in)
3. mouth     within 6 mm of the convex hull of 48-59 (outer lips)
4. forehead  above the highest brow landmark (y > max y of 17-26), or the glabella: above
             the nose bridge landmark 27 and between the inner brow ends 21 and 22
5. jaw       below the lowest outer-lip landmark (y < min y of 48-59), or within 15 mm of the
             jawline polyline 2-14
6. cheeks    everything else (between the brows' top and the lower lip, outside the above;
             laterally this includes the temples below the brows and the pre-auricular area)
"""

from __future__ import annotations

import numpy as np

from ..model.topology import convex_hull_2d, polygon_distance

NAMES = ("nose", "mouth", "eyes", "forehead", "cheeks", "jaw")

DEFINITION = (
    "face-aligned frame from GT landmarks (origin: eye-centre midpoint; x: right->left eye centre; "
    "y: mouth centre->eyes, orthogonalised; z out of the face); frontal (x, y) projection; first "
    "match wins: eyes = within 5 mm of the hull of brow+eye landmarks 17-21+36-41 or 22-26+42-47; "
    "nose = within 5 mm of the hull of 27-35+39+42; mouth = within 6 mm of the hull of 48-59; "
    "forehead = above the highest brow landmark (17-26), or above 27 and between 21 and 22 in x; "
    "jaw = below the lowest outer-lip landmark (48-59) or within 15 mm of the jawline polyline 2-14; "
    "cheeks = the rest")

_EYE_R = list(range(17, 22)) + list(range(36, 42))
_EYE_L = list(range(22, 27)) + list(range(42, 48))
_NOSE = list(range(27, 36)) + [39, 42]
_MOUTH = list(range(48, 60))


def face_frame(landmarks: np.ndarray) -> np.ndarray:
    """4x4 transform from the landmarks' frame to the face-aligned frame described above.

    landmarks: (68, 3) Multi-PIE order.
    """
    lm = np.asarray(landmarks, np.float64)
    eye_r, eye_l = lm[36:42].mean(axis=0), lm[42:48].mean(axis=0)
    origin = 0.5 * (eye_r + eye_l)
    x = eye_l - eye_r
    x /= np.linalg.norm(x)
    y = origin - lm[48:60].mean(axis=0)
    y -= (y @ x) * x
    y /= np.linalg.norm(y)
    r = np.stack([x, y, np.cross(x, y)])   # rows: the frame's axes
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = -r @ origin
    return t


def label(points: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Region index (M,) into NAMES of each face point (M, 3), same frame as the landmarks."""
    frame = face_frame(landmarks)
    xy = (np.asarray(points, np.float64) @ frame[:3, :3].T + frame[:3, 3])[:, :2]
    lm = (np.asarray(landmarks, np.float64) @ frame[:3, :3].T + frame[:3, 3])[:, :2]

    def near_hull(idx, margin):
        return polygon_distance(xy, convex_hull_2d(lm[idx])) <= margin

    rules = [
        ("eyes", near_hull(_EYE_R, 0.005) | near_hull(_EYE_L, 0.005)),
        ("nose", near_hull(_NOSE, 0.005)),
        ("mouth", near_hull(_MOUTH, 0.006)),
        ("forehead", (xy[:, 1] > lm[17:27, 1].max())
         | ((xy[:, 1] > lm[27, 1]) & (xy[:, 0] > lm[21, 0]) & (xy[:, 0] < lm[22, 0]))),
        ("jaw", (xy[:, 1] < lm[48:60, 1].min()) | (_polyline_distance(xy, lm[2:15]) <= 0.015)),
    ]
    out = np.full(len(xy), NAMES.index("cheeks"), np.int64)
    # apply in reverse so that the first matching rule is the one that sticks
    for name, hit in reversed(rules):
        out[hit] = NAMES.index(name)
    return out


def _polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """2D distance (M,) of points (M, 2) to an open polyline (P, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(ap - t[..., None] * ab[None], axis=-1).min(axis=1)
