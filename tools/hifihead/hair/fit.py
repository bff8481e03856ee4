"""Choosing a library style from the measured attributes, and fitting it to the head.

The style is the one whose parameters are nearest to the attributes: a weighted sum of
mismatches (length class, hairline height, volume, fringe, tie), each weight one "typical
measurement error" (``COST_SCALE``). The chosen style is then regenerated on the subject's
own head (``shells.generate``) with the measured hairline, volume and length, each kept near
the style's own value, tinted with the de-lit colour.
"""

from __future__ import annotations

import numpy as np

from ..color import srgb_encode
from . import shells
from .estimate import BALD_COVERAGE, Attributes
from .styles import StyleParams

COST_SCALE = {"length_class": 3.0, "hairline_m": 0.015, "volume_m": 0.012, "fringe": 2.0, "tie": 3.0}


def style_costs(attrs: Attributes, styles: list[StyleParams]) -> dict[str, float]:
    """Mismatch cost of every style (lower is nearer); bald is free when the scalp is bare."""
    costs = {}
    bare = attrs.coverage < BALD_COVERAGE or attrs.length_class == "bald"
    for s in styles:
        if s.volume <= 0:
            costs[s.name] = 0.0 if bare else 99.0
            continue
        c = 0.0 if not bare else 50.0
        c += COST_SCALE["length_class"] * (s.length_class != attrs.length_class)
        if attrs.hairline_m is not None:
            own = s.fringe if s.fringe is not None else s.hairline
            c += abs(attrs.hairline_m - own) / COST_SCALE["hairline_m"]
        c += abs(attrs.volume_m - s.volume) / COST_SCALE["volume_m"]
        c += COST_SCALE["fringe"] * (attrs.fringe != (s.fringe is not None))
        c += COST_SCALE["tie"] * (attrs.tie != s.extra)
        costs[s.name] = round(float(c), 4)
    return costs


def choose(attrs: Attributes, styles: list[StyleParams]) -> tuple[StyleParams, dict[str, float]]:
    costs = style_costs(attrs, styles)
    best = min(styles, key=lambda s: (costs[s.name], s.volume))
    return best, costs


def fitted_params(style: StyleParams, attrs: Attributes) -> StyleParams:
    """The style with the measured hairline, volume and length (within the style's range)."""
    hairline = None if style.fringe is not None else attrs.hairline_m
    return style.adjusted(hairline=hairline, volume=attrs.volume_m or None, length=attrs.length_m or None)


def albedo_rgba(mesh: shells.HairMesh, colour_linear: np.ndarray) -> np.ndarray:
    """hair_albedo.png's pixels (R, R, 4) uint8: sRGB colour x strand luminance, alpha = coverage."""
    rgb = srgb_encode(np.clip(np.asarray(colour_linear, np.float32)[None, None] * mesh.luminance[..., None], 0, 1))
    return (np.concatenate([rgb, mesh.coverage[..., None]], -1) * 255 + 0.5).astype(np.uint8)


def scale_to_mean(head_vertices: np.ndarray, mean_vertices: np.ndarray, skin_triangles: np.ndarray,
                  landmarks: np.ndarray) -> float:
    """Skull radius of the head over the model mean's (how much the style was scaled)."""
    a = shells.head_frame(head_vertices, skin_triangles, head_vertices[landmarks]).radius
    b = shells.head_frame(mean_vertices, skin_triangles, mean_vertices[landmarks]).radius
    return float(a / b)
