"""Procedural skin maps for the face UV tile: a de-lit albedo and a matching normal map.

Color comes from two chromophore maps through the spectral model (``spectral``): melanin
(skin tone, freckles, moles, darker under-eyes) and haemoglobin (redder lips, flushed cheeks,
nose and ears), each the subject's base value times low-frequency mottling and anatomical
factors (``anatomy``). No light is baked in: there is no shading, no ambient occlusion, no
specular, so the albedo is de-lit by construction. Eyebrow and stubble hairs are composited
over the skin (``hair``); pores darken it slightly.

Relief is one height map in millimetres (``relief``): pores, fine wrinkles, lip furrows,
micro-texture and raised hairs. The normal map is its tangent-space normal (see
``normal_map``), so the albedo's pores and hairs and the normal map's dimples coincide.
Every map covers UV tile 0 (``render.uv`` texel convention) and is padded beyond the UV
charts with the nearest chart texel.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from . import anatomy, hair, relief
from .face_uv import FaceUV
from ..color import luminance
from .spectral import skin_lut, skin_rgb

# full-beard follicle density that counts as "dense" for the beard shadow
_FULL_STUBBLE = 0.7


@dataclass(frozen=True)
class SkinParams:
    """One subject's skin. Chromophores as volume fractions (see ``spectral``), lengths in mm,
    the rest unitless amplitudes."""

    melanin: float               # epidermal melanin: 0.006 very fair .. 0.45 very dark
    eumelanin_fraction: float    # eumelanin share of the melanin (the rest is pheomelanin)
    haemoglobin: float           # dermal blood volume fraction
    oxygenation: float           # blood oxygen saturation
    mottling: float              # std of log chromophore variation at 3-20 mm scales
    cheek_flush: float           # extra blood on the cheeks (x base, at the centre)
    nose_redness: float
    ear_redness: float
    lip_blood: float             # lip haemoglobin, multiple of the base
    lip_melanin: float           # lip melanin, multiple of the base
    under_eye: float             # darker, bluer tear troughs (0..1)
    age: float                   # 0..1: number and depth of wrinkles
    pore_density: float          # multiple of the regional pore density
    pore_depth: float            # mm
    pore_darkening: float        # albedo loss at a pore's centre (fraction)
    wrinkle_depth: float         # mm, deepest fine wrinkle
    micro_relief: float          # mm, std of the skin's fine grain
    freckles: float              # freckles per mm^2 where they gather (0 = none)
    freckle_strength: float      # melanin multiple added at a freckle's centre
    moles: int
    hair_eumelanin: float        # hair pigment (d'Eon et al. 2011 absorption units)
    hair_pheomelanin: float
    brow: hair.BrowShape
    stubble: hair.StubbleShape | None

    @property
    def hair_rgb(self) -> np.ndarray:
        return hair_color(self.hair_eumelanin, self.hair_pheomelanin)

    @property
    def brow_rgb(self) -> np.ndarray:
        """Brow hair: darker than scalp hair, and never lighter than 60 % of the skin."""
        rgb = 0.65 * self.hair_rgb
        limit = 0.6 * float(luminance(self.base_rgb))
        return rgb * min(1.0, limit / max(float(luminance(rgb)), 1e-6))

    @property
    def base_rgb(self) -> np.ndarray:
        """The albedo of unremarkable skin (the map's seam value, and UV tile 1's color)."""
        return skin_rgb(self.melanin, self.haemoglobin, self.eumelanin_fraction, self.oxygenation)


def hair_color(eumelanin: float, pheomelanin: float) -> np.ndarray:
    """Diffuse linear RGB (3,) of hair with the given pigments: Beer-Lambert absorption with
    d'Eon et al.'s eumelanin / pheomelanin cross-sections, plus a small floor."""
    sigma = eumelanin * np.array([0.419, 0.697, 1.37]) + pheomelanin * np.array([0.187, 0.4, 1.05])
    return 0.6 * np.exp(-sigma) + 0.012


def draw_skin_params(rng: np.random.Generator, stubble_probability: float = 0.35) -> SkinParams:
    """A random subject's skin. Melanin is log-uniform over 0.006-0.45 so the population spans
    very fair to very dark skin evenly in darkness."""
    melanin = float(np.exp(rng.uniform(np.log(0.006), np.log(0.45))))
    fair = melanin < 0.03
    if melanin > 0.08:
        eu, pheo = rng.uniform(4.0, 10.0), rng.uniform(0.0, 0.4)
    elif fair and rng.random() < 0.1:
        eu, pheo = rng.uniform(0.2, 0.6), rng.uniform(1.0, 2.0)          # red hair
    else:
        # blond is for fair skin; medium skin has brown to black hair
        lightest = 0.4 if fair else 1.5
        eu, pheo = float(np.exp(rng.uniform(np.log(lightest), np.log(10.0)))), rng.uniform(0.0, 0.6)
    age = float(rng.uniform(0.0, 1.0))
    freckled = rng.random() < (0.55 if fair else 0.1)
    return SkinParams(
        melanin=melanin, eumelanin_fraction=float(rng.uniform(0.6, 0.95)),
        haemoglobin=float(np.exp(rng.uniform(np.log(0.008), np.log(0.03)))),
        oxygenation=float(rng.uniform(0.65, 0.85)), mottling=float(rng.uniform(0.04, 0.12)),
        cheek_flush=float(rng.uniform(0.0, 1.5)), nose_redness=float(rng.uniform(0.0, 0.8)),
        ear_redness=float(rng.uniform(0.2, 1.0)),
        lip_blood=float(rng.uniform(3.0, 7.0)), lip_melanin=float(rng.uniform(0.6, 1.3)),
        under_eye=float(rng.uniform(0.0, 1.0)), age=age,
        pore_density=float(rng.uniform(0.6, 1.5)), pore_depth=float(rng.uniform(0.02, 0.06)),
        pore_darkening=float(rng.uniform(0.08, 0.22)),
        wrinkle_depth=float((0.02 + 0.1 * age) * rng.uniform(0.7, 1.3)),
        micro_relief=float(rng.uniform(0.004, 0.01)),
        freckles=float(rng.uniform(0.03, 0.15)) if freckled else 0.0,
        freckle_strength=float(rng.uniform(0.6, 2.0)),
        moles=int(rng.poisson(1.5)),
        hair_eumelanin=float(eu), hair_pheomelanin=float(pheo),
        brow=hair.draw_brow_shape(rng),
        stubble=hair.draw_stubble_shape(rng) if rng.random() < stubble_probability else None)


@dataclass
class SkinMaps:
    """albedo, normal: (R, R, 3) float32 (linear RGB; unit tangent-space normals);
    height: (R, R) float32 mm; melanin, haemoglobin: (R, R) float32 chromophore maps."""

    albedo: np.ndarray
    normal: np.ndarray
    height: np.ndarray
    melanin: np.ndarray
    haemoglobin: np.ndarray


@dataclass
class _Anatomy:
    lips: np.ndarray
    seam: np.ndarray
    cheeks: np.ndarray
    nose: np.ndarray
    ears: np.ndarray
    eyelids: np.ndarray
    under_eyes: np.ndarray
    sun: np.ndarray
    forehead: np.ndarray
    beard: np.ndarray
    pore_density: np.ndarray


_ANATOMY: dict[int, tuple[FaceUV, _Anatomy]] = {}


def face_anatomy(space: FaceUV) -> _Anatomy:
    """The subject-independent weight maps of a FaceUV, computed once per FaceUV."""
    hit = _ANATOMY.get(id(space))
    if hit is not None and hit[0] is space:
        return hit[1]
    lips = anatomy.lips(space)
    sides = (anatomy.RIGHT, anatomy.LEFT)
    a = _Anatomy(
        lips=lips,
        seam=anatomy.smoothstep(3.0, 20.0, space.border_mm),
        cheeks=np.maximum.reduce([anatomy.blob(space, anatomy.cheek_centre(space, s), 16.0, (1.1, 1.0, 1.2))
                                  for s in sides]),
        nose=anatomy.nose_tip_and_wings(space),
        ears=anatomy.ears(space), eyelids=anatomy.eyelids(space),
        under_eyes=np.maximum.reduce([anatomy.under_eye(space, s) for s in sides]),
        sun=anatomy.nose_bridge_and_cheeks(space), forehead=anatomy.forehead(space),
        beard=anatomy.beard(space, lips),
        pore_density=relief.pore_density(space, lips))
    _ANATOMY.clear()                       # one resolution at a time is plenty
    _ANATOMY[id(space)] = (space, a)
    return a


def normal_map(space: FaceUV, height_mm: np.ndarray) -> np.ndarray:
    """Tangent-space unit normals (R, R, 3) float32 of a height map (R, R) in mm.

    Frame per texel: x = tangent (direction of increasing u on the surface), y = bitangent
    (increasing v, i.e. up the image; OpenGL / MikkTSpace convention, "Y+"), z = the surface
    normal. A renderer recovers the perturbed normal as normalize(n.x T + n.y B + n.z N)
    with T, B from the mesh's UV derivatives. The map is (-dh/dt, -dh/db, 1) normalised:
    the normal of the surface displaced by the height along its normal, to first order.
    """
    gx = cv2.Sobel(height_mm, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(height_mm, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    m = space.gradient_to_tangent
    g_t = m[..., 0, 0] * gx + m[..., 0, 1] * gy
    g_b = m[..., 1, 0] * gx + m[..., 1, 1] * gy
    n = np.stack([-g_t, -g_b, np.ones_like(g_t)], axis=-1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _moles(space: FaceUV, rng: np.random.Generator, count: int) -> np.ndarray:
    """A few round dark spots (R, R) in 0..1, 1-3 mm across, anywhere on the facial skin."""
    out = np.zeros(space.inside.shape, np.float32)
    step = max(1, space.resolution // 256)
    skin = np.argwhere((space.inside & (space.border_mm > 10))[::step, ::step]) * step
    if count == 0 or len(skin) == 0:
        return out
    for r, c in skin[rng.integers(0, len(skin), count)]:
        radius = rng.uniform(0.5, 1.5)
        centre = space.position[r, c]
        win = space.window(centre, 3 * radius + 2)
        d = np.linalg.norm(space.position[win] - centre, axis=-1)
        out[win] = np.maximum(out[win], anatomy.smoothstep(radius, radius * 0.6, d))
    return out


def _chromophores(space: FaceUV, a: _Anatomy, p: SkinParams, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(melanin, haemoglobin, deoxygenated share) maps (R, R): base x mottling x anatomy,
    the variation fading out towards the tile-1 seam."""
    ppm = space.px_per_mm
    shape = space.inside.shape
    # albedo falls off exponentially with melanin: the same relative melanin variation would
    # blotch dark skin, so damp it as melanin grows
    melanin_noise = relief.fractal_noise(rng, shape, 18 * ppm) * np.float32(p.mottling * 0.08 / (0.08 + p.melanin))
    blood_noise = relief.fractal_noise(rng, shape, 10 * ppm) * np.float32(p.mottling)
    melanin = np.float32(p.melanin) * np.exp(melanin_noise * a.seam)
    blood = np.float32(p.haemoglobin) * np.exp(blood_noise * a.seam)
    blood *= 1 + a.seam * (p.cheek_flush * a.cheeks + p.nose_redness * a.nose + p.ear_redness * a.ears
                           + 0.4 * a.eyelids + 0.8 * p.under_eye * a.under_eyes)
    # (damped on dark skin like the mottling: a small melanin excess already darkens it a lot)
    melanin *= 1 + (0.6 * p.under_eye * a.under_eyes + 0.15 * a.eyelids) * np.float32(0.12 / (0.12 + p.melanin))
    melanin *= 1 + (p.lip_melanin - 1) * a.lips
    blood *= 1 + (p.lip_blood - 1) * a.lips
    if p.freckles > 0:
        dots = relief.random_dots(rng, p.freckles * a.sun * a.seam * space.area_mm2, rng.uniform(0.4, 0.8) * ppm)
        melanin *= 1 + p.freckle_strength * np.clip(dots, 0, 1)
    melanin *= 1 + 2.5 * _moles(space, rng, p.moles)
    # dark circles are partly venous blood: bluer
    deoxy = np.clip(0.7 * p.under_eye * a.under_eyes, 0, 1)
    return melanin, blood, deoxy


def _relief(space: FaceUV, a: _Anatomy, p: SkinParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(height mm, pore shape 0..1) maps (R, R): pores, wrinkles, lip furrows, fine grain."""
    pores = relief.pores(space, rng, a.pore_density * np.float32(p.pore_density)) * a.seam
    height = -np.float32(p.pore_depth) * pores
    height += np.float32(p.micro_relief) * relief.micro_relief(space, rng)
    wrinkles = np.maximum(relief.forehead_lines(space, rng, p.age, a.forehead), relief.crows_feet(space, rng, p.age))
    if p.age > 0.4:
        wrinkles = np.maximum(wrinkles, 0.6 * (p.age - 0.4) / 0.6 * relief.glabella_lines(space, rng))
    height -= np.float32(p.wrinkle_depth) * wrinkles
    height -= np.float32(3 * p.wrinkle_depth * p.age) * relief.nasolabial_folds(space, rng)
    height -= np.float32(0.3 * p.wrinkle_depth + 0.008) * relief.lip_lines(space, rng, a.lips)
    return height, pores


def _add_hair(space: FaceUV, a: _Anatomy, p: SkinParams, rng: np.random.Generator,
              albedo: np.ndarray, height: np.ndarray) -> None:
    """Composite brows (always) and stubble (some subjects) into albedo and height, in place."""
    shape = space.inside.shape
    lines, strength = zip(*(hair.brow_hairs(space, rng, p.brow, s) for s in (anatomy.RIGHT, anatomy.LEFT)))
    brows = hair.draw_polylines(shape, np.concatenate(lines), np.concatenate(strength))
    if p.stubble is not None:
        hair_rgb = p.hair_rgb.astype(np.float32)
        s_lines, s_strength, follicles = hair.stubble_hairs(space, rng, p.stubble, a.beard)
        # hair below the skin shows through as a grey-blue shadow where follicles are dense
        density = cv2.GaussianBlur(follicles / np.maximum(space.area_mm2, 1e-6), (0, 0), max(1.5 * space.px_per_mm, 0.5))
        shadow = np.clip(density / _FULL_STUBBLE, 0, 1) * np.float32(p.stubble.shadow)
        tint = np.array([0.55, 0.58, 0.66], np.float32) * (0.5 + 0.5 * hair_rgb / max(hair_rgb.max(), 1e-6))
        albedo *= 1 - shadow[..., None] * (1 - tint)
        stubble = hair.draw_polylines(shape, s_lines, s_strength)
        height += np.float32(0.02) * stubble
        albedo[:] = albedo * (1 - stubble[..., None]) + hair_rgb * stubble[..., None]
    height += np.float32(0.04) * brows
    albedo[:] = albedo * (1 - brows[..., None]) + p.brow_rgb.astype(np.float32) * brows[..., None]


def skin_maps(space: FaceUV, params: SkinParams, rng: np.random.Generator) -> SkinMaps:
    """Albedo, normal and height maps of one subject's face tile."""
    a = face_anatomy(space)
    melanin, blood, deoxy = _chromophores(space, a, params, rng)
    lut = skin_lut(params.eumelanin_fraction, params.oxygenation)
    venous = skin_lut(params.eumelanin_fraction, 0.3)
    albedo = lut.lookup(melanin, blood) * (1 - deoxy[..., None]) + venous.lookup(melanin, blood) * deoxy[..., None]
    height, pores = _relief(space, a, params, rng)
    albedo *= (1 - np.float32(params.pore_darkening) * pores)[..., None]
    _add_hair(space, a, params, rng, albedo, height)

    albedo = space.pad(np.clip(albedo, 0, 1).astype(np.float32))
    height = space.pad(height.astype(np.float32))
    return SkinMaps(albedo=albedo, normal=normal_map(space, height), height=height,
                    melanin=space.pad(melanin.astype(np.float32)), haemoglobin=space.pad(blood.astype(np.float32)))


def params_json(p: SkinParams) -> dict[str, Any]:
    """SkinParams as plain JSON types, with the derived colors (linear RGB)."""
    d = asdict(p)
    d["hair_rgb"] = [float(c) for c in p.hair_rgb]
    d["brow_rgb"] = [float(c) for c in p.brow_rgb]
    d["base_rgb"] = [float(c) for c in p.base_rgb]
    d["freckled"] = p.freckles > 0
    return d
