"""Colors of everything the face map does not cover: eyes, teeth, mouth, lashes, the back of
the head (UV tile 1), as per-part linear RGB and as per-vertex colors of the mesh.

The ICT eyeball is two shells: the inner one (vertex set ``iris_*``) carries the iris and
sclera, the outer one (``sclera_*``) is the cornea and wet layer, transparent in the original
renderer. Per-vertex color paints both with the same pattern, by the angle from the eye's
optical axis (pupil, iris with radial streaks, collarette and limbal ring, then sclera), so an
opaque renderer or a PLY viewer shows the iris.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from ..model.package import MorphableModel
from .face_uv import FaceUV, face_triangles
from .heads import part_vertices, per_model_cache
from .skin import SkinParams

IRIS_COLORS = {                         # linear RGB of the iris stroma
    "dark_brown": (0.045, 0.022, 0.010), "brown": (0.11, 0.050, 0.020), "hazel": (0.17, 0.11, 0.045),
    "green": (0.10, 0.15, 0.07), "blue": (0.11, 0.19, 0.30), "grey": (0.20, 0.23, 0.26),
}
# iris color probabilities by skin tone (fair < 0.03 melanin <= medium < 0.08 <= dark)
_IRIS_ODDS = {
    "fair": {"blue": 0.33, "brown": 0.18, "hazel": 0.15, "green": 0.14, "grey": 0.1, "dark_brown": 0.1},
    "medium": {"brown": 0.45, "dark_brown": 0.3, "hazel": 0.15, "green": 0.05, "blue": 0.05},
    "dark": {"dark_brown": 0.75, "brown": 0.25},
}
IRIS_DEGREES = 24.0                      # angular radius of the iris seen from the eyeball centre


@dataclass(frozen=True)
class EyeParams:
    iris_name: str
    iris_rgb: tuple[float, float, float]
    pupil_fraction: float     # pupil radius / iris radius
    streaks: float            # radial streak contrast
    limbal_ring: float        # darkening at the iris border
    streak_phase: tuple[float, float]
    sclera_rgb: tuple[float, float, float]


def draw_eye_params(rng: np.random.Generator, melanin: float) -> EyeParams:
    tone = "fair" if melanin < 0.03 else "medium" if melanin < 0.08 else "dark"
    names = list(_IRIS_ODDS[tone])
    p = np.array([_IRIS_ODDS[tone][n] for n in names])
    name = str(rng.choice(names, p=p / p.sum()))
    iris = np.array(IRIS_COLORS[name]) * np.exp(rng.normal(0, 0.15, 3))
    sclera = np.array([0.66, 0.62, 0.57]) * rng.uniform(0.88, 1.05) + np.array([0.03, -0.01, -0.01]) * rng.uniform(0, 1)
    return EyeParams(iris_name=name, iris_rgb=tuple(float(c) for c in iris),
                     pupil_fraction=float(rng.uniform(0.3, 0.45)), streaks=float(rng.uniform(0.15, 0.4)),
                     limbal_ring=float(rng.uniform(0.3, 0.7)),
                     streak_phase=tuple(float(a) for a in rng.uniform(0, 2 * np.pi, 2)),
                     sclera_rgb=tuple(float(c) for c in sclera))


def draw_part_colors(rng: np.random.Generator, skin: SkinParams) -> dict[str, tuple[float, float, float]]:
    """Linear RGB per model part for the parts without a map (face tile excluded)."""
    base = skin.base_rgb
    teeth = np.array([0.64, 0.57, 0.44]) * rng.uniform(0.8, 1.05) * np.array([1, 1, rng.uniform(0.8, 1.1)])
    gums = np.array([0.42, 0.11, 0.10]) * rng.uniform(0.8, 1.2)
    colors = {
        "head_neck": base, "face": base,
        "mouth_socket": np.array([0.12, 0.025, 0.022]) * rng.uniform(0.8, 1.2),
        "gums_tongue": gums, "teeth": teeth,
        "eye_socket_left": 0.5 * base + np.array([0.06, 0.0, 0.0]),
        "lacrimal_left": np.array([0.50, 0.22, 0.20]) * rng.uniform(0.85, 1.1),
        "eye_blend_left": 0.6 * base, "eye_occlusion_left": 0.35 * base,
        "eyelashes_left": 0.5 * skin.hair_rgb,
    }
    for part in ("eye_socket", "lacrimal", "eye_blend", "eye_occlusion", "eyelashes"):
        colors[f"{part}_right"] = colors[f"{part}_left"]
    return {k: tuple(float(c) for c in np.clip(v, 0, 1)) for k, v in colors.items()}


def _eye_geometry(model: MorphableModel, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices of the eyeball (M,), centre (3,), unit optical axis (3,)) from the mean shape:
    a least-squares sphere, the axis towards the outer shell's corneal apex."""
    def make():
        idx = part_vertices(model, [f"eyeball_{side}"])
        p = model.mean[idx].astype(np.float64)
        a = np.c_[2 * p, np.ones(len(p))]
        centre = np.linalg.lstsq(a, (p ** 2).sum(axis=1), rcond=None)[0][:3]
        outer = model.mean[model.vertex_sets[f"sclera_{side}"]].astype(np.float64)
        apex = outer[np.argmax(outer[:, 2])]
        return idx, centre, (apex - centre) / np.linalg.norm(apex - centre)
    return per_model_cache(model, ("eye", side), make)


def eye_pattern(q: np.ndarray, axis: np.ndarray, eye: EyeParams, iris_degrees: float = IRIS_DEGREES) -> np.ndarray:
    """Linear RGB (M, 3) of eyeball points q (M, 3) given relative to the eyeball centre, by
    the angle from the unit optical axis (3,): pupil, iris with radial streaks, collarette and
    limbal ring out to ``iris_degrees``, then sclera."""
    phase = eye.streak_phase
    dist = np.linalg.norm(q, axis=1)
    angle = np.degrees(np.arccos(np.clip(q @ axis / np.maximum(dist, 1e-12), -1, 1)))
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    around = np.arctan2(q @ e2, q @ e1)
    r = angle / iris_degrees                                          # 1 at the limbus
    iris = np.asarray(eye.iris_rgb)
    streak = 1 + eye.streaks * (np.sin(13 * around + phase[0]) * np.sin(7 * around + phase[1]))
    collarette = 1 + 0.5 * np.exp(-0.5 * ((r - eye.pupil_fraction - 0.15) / 0.06) ** 2)
    limbus = 1 - eye.limbal_ring * np.clip((r - 0.8) / 0.2, 0, 1)
    col = iris[None] * (streak * collarette * limbus)[:, None]
    col = np.where((r < eye.pupil_fraction)[:, None], 0.008, col)
    sclera = np.asarray(eye.sclera_rgb)[None] * (1 - 0.12 * np.clip((angle - 60) / 40, 0, 1))[:, None]
    blend = np.clip((r - 1.0) / 0.08, 0, 1)[:, None]
    return np.clip(col * (1 - blend) + sclera * blend, 0, 1)


def eye_vertex_colors(model: MorphableModel, eye: EyeParams) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per eye ("left", "right"): (eyeball vertex indices (M,), linear RGB (M, 3))."""
    out = {}
    for side in ("left", "right"):
        idx, centre, axis = _eye_geometry(model, side)
        out[side] = (idx, eye_pattern(model.mean[idx].astype(np.float64) - centre, axis, eye))
    return out


def vertex_colors(model: MorphableModel, space: FaceUV, albedo: np.ndarray, skin: SkinParams,
                   parts: dict[str, tuple[float, float, float]], eye: EyeParams) -> np.ndarray:
    """Linear RGB (N, 3) per vertex: part colors, the face map (blurred to the mesh's ~2 mm
    vertex spacing) at face-tile vertices, and the eye pattern on the eyeballs."""
    colors = np.tile(np.asarray(skin.base_rgb, np.float32), (model.n_vertices, 1))
    for p, name in enumerate(model.part_names):
        if name in parts:
            colors[np.unique(model.triangles[model.triangle_part == p])] = parts[name]
    in_face = np.unique(model.triangles[face_triangles(model)])
    sigma = 1.0 * space.px_per_mm
    smooth = cv2.GaussianBlur(albedo, (0, 0), sigma) if sigma > 0.3 else albedo
    px = space.vertex_px[in_face].astype(np.float32)
    sampled = cv2.remap(smooth, px[:, 0:1], px[:, 1:2], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    colors[in_face] = sampled[:, 0]
    for idx, col in eye_vertex_colors(model, eye).values():
        colors[idx] = col
    return colors


def eye_params_json(eye: EyeParams) -> dict[str, Any]:
    return asdict(eye)
