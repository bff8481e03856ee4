"""Terraced depth that was smoothed after its quantisation: the blur's forward model in the
depth refinement.

A Portrait photo's depth is quantised into terraces and then filtered (the phone's filter;
select-frames' bilateral filter, a ~1 px Gaussian on the face). The filter rounds every curved
feature (nose, lips, eye corners): the depth is G * z, off from z by ~ sigma^2 / 2 times its
Laplacian, and a fit of the model's surface to it fits that rounded face. On the optimize test
scene the blur alone (1 px, no terraces) left the geometry-first fit at 0.45 mm against 0.16
on the clean depth, and the terraces alone (no blur) at 0.60: the blur is what the smoothed
terraces cost, and it is not noise but a bias.

Forward model: the data is compared with the blurred model, d ~ G * z_model. Linearised as a
correction of the data by the model's own blur, rendered from the previous pass,

    d' = d + (z_m - G * z_m),   so that   d' - z_m = d - G * z_m,

the forward model's residual (its Jacobian taken as the identity's; the fixed point is where
the blurred model explains the data). ``offsets`` renders z_m per view and returns d' - d.

The blur is unknown in general (a smooth surface blurred looks like a smoother surface); the
terraces reveal it: raw terraces put every value on the quantisation grid, a blur moves the
values near each riser off it, and ``quality.terrace_blur_px`` finds the sigma that does so to
the measured degree. Only views with a terrace step get a correction: clean depth is untouched.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..capture.camera import Intrinsics
from ..render.raycast import raycast
from . import depth_surface as DS
from . import quality as Q


@dataclass
class Terraces:
    """One view's terraces: the grid offset + k step (metres) and the blur (depth pixels)."""

    step_m: float
    offset_m: float
    blur_px: float

    def to_dict(self) -> dict:
        return asdict(self)


def model_depth(vertices_cam: np.ndarray, triangles: np.ndarray, K: Intrinsics) -> np.ndarray:
    """(H, W) depth (metres, 0 = no hit) of a mesh given in the camera frame (N, 3), (F, 3)."""
    return np.asarray(raycast(vertices_cam, triangles, K).depth, np.float64)


def face_pixels(depth: np.ndarray, zm: np.ndarray, near_m: float) -> np.ndarray:
    """(H, W) bool: valid depth where the model is drawn and within ``near_m`` of it (hair and
    background the model does not explain are left out)."""
    return (depth > 0) & (zm > 0) & (np.abs(depth - zm) < near_m)


def blur_offset(depth: np.ndarray, zm: np.ndarray, t: Terraces, quantised: bool) -> np.ndarray:
    """(H, W) metres to add to ``depth`` (H, W; 0 = none): z_m - G * z_m (``quantised``:
    z_m - G * Q(z_m), the terraces forward-modelled too) wherever the model's depth ``zm``
    (H, W; 0 = not drawn) and the data are, the blur over the data's valid pixels (the data
    stands in for the model beyond it, so that the blur at the face's edge sees what the
    filter saw). Also where the data is far from the model: at an occluding edge (the nose in
    a side view) the filter smeared the two sides together, and the model's sharp edge blurred
    is what explains that smear (only the face pixels within 5 mm of the model gave 0.52 mm on
    the test scene, against 0.21)."""
    valid = depth > 0
    drawn = valid & (zm > 0)
    zq = Q.quantise(zm, t.step_m, t.offset_m) if quantised and t.step_m > 0 else zm
    return np.where(drawn, zm - Q.normalized_blur(np.where(drawn, zq, depth), valid, t.blur_px), 0.0)


def offsets(views_dir: Path, views: list[dict], poses: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
            terraces: list[Terraces | None], quantised: bool,
            drop: list[np.ndarray | None] | None = None) -> list[np.ndarray | None]:
    """Per view, None (no terraces) or the (H, W) correction ``blur_offset`` of its depth with
    the model (``vertices`` (N, 3) model frame, ``triangles`` (F, 3)) placed by ``poses`` (B, 4,
    4, model -> camera). ``drop``: per view None or an (H, W) bool mask of pixels left out."""
    out: list[np.ndarray | None] = []
    for i, (v, T, t) in enumerate(zip(views, poses, terraces)):
        if t is None:
            out.append(None)
            continue
        depth, K = DS.read_depth(views_dir, v)
        if drop is not None and drop[i] is not None and drop[i].shape == depth.shape:
            depth = np.where(drop[i], 0.0, depth)
        zm = model_depth(vertices @ T[:3, :3].T + T[:3, 3], triangles, K)
        out.append(blur_offset(depth, zm, t, quantised))
    return out


def estimate(views_dir: Path, views: list[dict], poses: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
             steps_mm: list[float], near_m: float, max_px: float = 3.0) -> list[Terraces | None]:
    """Per view its terraces, from the face pixels of the full-resolution depth (where the
    model placed by ``poses`` is drawn, within ``near_m``): the grid (``quality.terrace_grid``,
    from the step the depth quality found) and the blur (``quality.terrace_blur_px``); None
    for views without a terrace step or with too few face pixels."""
    out: list[Terraces | None] = []
    for v, T, step in zip(views, poses, steps_mm):
        depth, K = DS.read_depth(views_dir, v)
        face = face_pixels(depth, model_depth(vertices @ T[:3, :3].T + T[:3, 3], triangles, K), near_m) \
            if step > 0 else None
        if face is None or face.sum() < 500:
            out.append(None)
            continue
        zmm = depth * 1e3
        q, o = Q.terrace_grid(zmm[face], step)
        out.append(Terraces(q * 1e-3, o * 1e-3, Q.terrace_blur_px(zmm, depth > 0, face, q, o, max_px)))
    return out
