"""Hair drawn as strokes in the face UV tile: eyebrows and stubble.

A hair is a short curved polyline from a root on the skin, drawn anti-aliased into a coverage
map (R, R) in [0, 1]. Lengths and widths are in millimetres and converted with the local
texel size, so a brow looks the same at any resolution; a hair thinner than a texel is drawn
one texel wide with its coverage reduced by the ratio.

Eyebrow hairs follow a direction field along the brow: at its head (near the nose) they point
up, along the body they lie towards the tail, and hairs from the upper and lower edges lean
towards the middle line, as real brows grow.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import anatomy
from .face_uv import FaceUV

_SHIFT = 4                                  # cv2 fixed-point bits: 1/16 px precision
_POINTS = 5                                 # polyline points per hair


@dataclass(frozen=True)
class BrowShape:
    """One subject's eyebrows (lengths in mm, angles in degrees)."""

    density: float          # hair roots per mm^2 of brow
    head_height: float      # brow height at its head (medial end)
    tail_height: float      # at its tail
    top_offset: float       # brow's upper edge above (+) or below the brow landmarks
    head_start: float       # where the brow starts, in units of the landmark curve (0 = inner landmark)
    tail_end: float         # where it ends (1 = outer landmark)
    hair_length: float      # typical hair length
    hair_width: float       # hair diameter
    head_angle: float       # hair angle to the brow axis at the head (90 = straight up)
    tail_angle: float       # at the tail
    convergence: float      # extra tilt of edge hairs towards the middle line
    curl: float             # total bend of a hair along its length
    opacity: float          # darkness of one hair


def draw_brow_shape(rng: np.random.Generator) -> BrowShape:
    """A random brow: thin to bushy, straight to arched, sparse to dense."""
    return BrowShape(
        density=float(rng.uniform(2.0, 5.0)),
        head_height=float(rng.uniform(7.0, 12.0)), tail_height=float(rng.uniform(2.5, 5.0)),
        top_offset=float(rng.uniform(-1.5, 1.5)),
        head_start=float(rng.uniform(-0.08, 0.05)), tail_end=float(rng.uniform(0.95, 1.12)),
        hair_length=float(rng.uniform(4.0, 8.0)), hair_width=float(rng.uniform(0.1, 0.16)),
        head_angle=float(rng.uniform(60.0, 90.0)), tail_angle=float(rng.uniform(5.0, 20.0)),
        convergence=float(rng.uniform(8.0, 25.0)), curl=float(rng.uniform(5.0, 25.0)),
        opacity=float(rng.uniform(0.75, 1.0)))


def draw_polylines(shape: tuple[int, int], lines: np.ndarray, intensity: np.ndarray, levels: int = 6) -> np.ndarray:
    """Anti-aliased 1-px polylines (K, P, 2) in pixel coordinates into a coverage map (H, W)
    float32 in [0, 1]; ``intensity`` (K,) in [0, 1] is quantised to ``levels`` passes."""
    canvas = np.zeros(shape, np.float32)
    if len(lines) == 0:
        return canvas
    q = np.clip(np.ceil(np.asarray(intensity) * levels), 1, levels).astype(int)
    pts = np.round(lines * (1 << _SHIFT)).astype(np.int32)
    for level in np.unique(q):
        layer = np.zeros(shape, np.uint8)
        sel = pts[q == level]
        cv2.polylines(layer, list(sel[:, :, None, :]), False, 255, 1, cv2.LINE_AA, _SHIFT)
        a = layer.astype(np.float32) * np.float32(level / levels / 255)
        canvas += a * (1 - canvas)                    # over-compositing of the passes
    return canvas


def _bent_lines(roots: np.ndarray, angle: np.ndarray, bend: np.ndarray, length_px: np.ndarray) -> np.ndarray:
    """Polylines (K, P, 2) from roots (K, 2) along image-space angle (K,) radians (0 = +x,
    pi/2 = up the image), turning by ``bend`` (K,) radians in total over ``length_px``."""
    steps = np.linspace(0, 1, _POINTS)
    a = angle[:, None] + bend[:, None] * steps[None, :-1]
    seg = (length_px / (_POINTS - 1))[:, None]
    d = np.stack([np.cos(a), -np.sin(a)], axis=-1) * seg[..., None]     # image y points down
    return np.concatenate([roots[:, None], roots[:, None] + np.cumsum(d, axis=1)], axis=1)


def _sample_texel_scale(space: FaceUV, px: np.ndarray) -> np.ndarray:
    x = np.clip(np.round(px[:, 0]).astype(int), 0, space.resolution - 1)
    y = np.clip(np.round(px[:, 1]).astype(int), 0, space.resolution - 1)
    return space.mm_per_px[y, x]


def brow_hairs(space: FaceUV, rng: np.random.Generator, shape: BrowShape, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Hair polylines (K, P, 2) px and coverage intensities (K,) of one eyebrow."""
    curve = anatomy.catmull_rom(space.landmarks_px[anatomy.BROW[side]], 32)   # inner -> outer, px
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s_curve = np.concatenate([[0], np.cumsum(seg)]) / seg.sum()
    tangent = np.gradient(curve, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    up = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    up *= np.where(up[:, 1] > 0, -1.0, 1.0)[:, None]                     # up the image = smaller row
    mm_px = float(np.median(_sample_texel_scale(space, curve)))
    length_mm = seg.sum() * mm_px

    def at(s):
        """Curve point, tangent and up at arc parameters s (extrapolated linearly outside 0..1)."""
        i = np.clip(np.searchsorted(s_curve, s) - 1, 0, len(curve) - 2)
        t = (s - s_curve[i]) / np.maximum(s_curve[i + 1] - s_curve[i], 1e-9)
        p = curve[i] + t[:, None] * (curve[i + 1] - curve[i])
        return p, tangent[i], up[i]

    s0, s1 = shape.head_start, shape.tail_end
    mean_height = 0.5 * (shape.head_height + shape.tail_height)
    n = int(rng.poisson(shape.density * (s1 - s0) * length_mm * mean_height * 0.8))
    s = rng.uniform(s0, s1, n)
    f = np.clip((s - s0) / (s1 - s0), 0, 1)                               # 0 at the head, 1 at the tail
    height = shape.tail_height + (shape.head_height - shape.tail_height) * (1 - f) ** 1.3
    across = rng.beta(1.6, 1.6, n)                                         # 0 bottom edge .. 1 top edge
    stray = rng.random(n) < 0.06
    across[stray] = rng.uniform(-0.5, 1.4, stray.sum())
    p, t, u = at(s)
    offset_px = (shape.top_offset - (1 - across) * height) / mm_px
    roots = p + u * offset_px[:, None]

    # direction: up at the head, along the brow at the tail, edges leaning to the middle
    theta = np.radians(shape.head_angle + (shape.tail_angle - shape.head_angle) * anatomy.smoothstep(0.0, 0.35, f)
                       - shape.convergence * (across - 0.5) * 2 * anatomy.smoothstep(0.05, 0.3, f)
                       + rng.normal(0, 8, n))
    d = np.cos(theta)[:, None] * t + np.sin(theta)[:, None] * u
    angle = np.arctan2(-d[:, 1], d[:, 0])                                  # image angle, y up
    # hairs curl back towards the brow axis: clockwise on the left brow (tail to the image
    # right), counter-clockwise on the right one
    towards_tail = np.sign(t[:, 0])
    bend = -np.radians(shape.curl) * np.exp(rng.normal(0, 0.3, n)) * towards_tail
    length = shape.hair_length * np.exp(rng.normal(0, 0.25, n)) * (0.45 + 0.55 * anatomy.smoothstep(0.0, 0.3, f))
    lines = _bent_lines(roots, angle, bend, length / mm_px)
    cover = min(1.0, shape.hair_width / mm_px)
    intensity = shape.opacity * cover * rng.uniform(0.6, 1.0, n) * np.where(stray, 0.5, 1.0)
    return lines, intensity


@dataclass(frozen=True)
class StubbleShape:
    density: float         # hairs per mm^2 where the beard is full
    length: float          # mm above the skin
    hair_width: float      # mm
    patchiness: float      # 0 = even, 1 = very patchy
    shadow: float          # darkening from the hair below the skin (0..1)


def draw_stubble_shape(rng: np.random.Generator) -> StubbleShape:
    return StubbleShape(density=float(rng.uniform(0.4, 0.9)), length=float(rng.uniform(0.3, 1.5)),
                        hair_width=float(rng.uniform(0.06, 0.1)), patchiness=float(rng.uniform(0.0, 0.5)),
                        shadow=float(rng.uniform(0.15, 0.45)))


def stubble_hairs(space: FaceUV, rng: np.random.Generator, shape: StubbleShape,
                  beard_weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stubble: hair polylines (K, P, 2), intensities (K,), and the follicle density map
    (R, R) (expected roots per texel) that also darkens the skin and dimples the relief."""
    from .relief import smooth_noise
    noise = smooth_noise(rng, beard_weight.shape, 20 * space.px_per_mm)
    patches = 1 - shape.patchiness * anatomy.smoothstep(-0.5, 1.0, noise)
    follicles = beard_weight * patches * shape.density * space.area_mm2
    u = rng.random(follicles.shape, dtype=np.float32)
    ys, xs = np.nonzero(u < follicles)
    roots = np.stack([xs, ys], axis=1).astype(np.float64) + rng.uniform(-0.5, 0.5, (len(xs), 2))
    mm_px = space.mm_per_px[ys, xs].astype(np.float64)
    # hair points down the face (image down), fanning a little
    angle = np.radians(-90 + rng.normal(0, 25, len(xs)))
    bend = np.radians(rng.normal(0, 15, len(xs)))
    length = shape.length * np.exp(rng.normal(0, 0.35, len(xs))) / mm_px
    lines = _bent_lines(roots, angle, bend, length)
    intensity = np.minimum(1.0, shape.hair_width / mm_px) * rng.uniform(0.5, 1.0, len(xs))
    return lines, intensity, follicles
