"""De-lit texture extraction: unwrap each view with optimize's shape and poses, divide out
its SH shading, blend the views into one low-resolution albedo (paper Sec. "Facial
Reflectance Synthesis", first step).

Per view and texel of UV tile 0 (``fitting.texture_init``): the texel's surface point and
normal in the camera (optimize's mesh and model -> camera pose), visibility by the z-buffer,
colour sampled from the linear image, quality weight = cos(normal, view ray). The shading is
optimize's model: irradiance = sum_k sh_k H_k(n) with the same basis (``render.sh
.sh_basis``) and the per-view 27 SH values, so albedo = colour / irradiance. Texels seen at
a grazing angle (cos < ``min_cos``), in an attached shadow (irradiance of any channel below
``shadow`` x that channel's median in the view) or with an implausible de-lit value (> 1.2 in
a channel) are dropped: their de-lit value divides noise by a small number. Each view's map
then takes its low spatial frequencies from optimize's global albedo (``low_band_match``): the
multi-view fit has the right colour and brightness over large areas, the single view's SH
error varies slowly over the face, the view's detail is kept. The views are then assigned and
Laplacian-pyramid blended as fit-init does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics
from ..color import luminance, srgb_decode_8bit
from ..errors import InputError
from ..fitting import texture_init as T
from ..geometry import vertex_normals
from ..model.package import MorphableModel

MIN_COS = 0.26          # drop texels seen beyond ~75 degrees from the normal
SHADOW = 0.35           # drop texels whose irradiance is below this fraction of the view's median
# The low band's scale: Gaussian sigma as a fraction of the UV tile (0 = off); 0.02 = 5 texels at
# 256 (~6 mm on the face). On two tuning heads (seed 4000) 0 / 0.01 / 0.02 / 0.03 / 0.05 gave a mean
# face PSNR of 33.07 / 33.40 / 33.49 / 33.47 / 33.40 dB (scripts/tune_regional_fit.py).
LOW_SIGMA = 0.02


@dataclass
class DelitTexture:
    albedo: np.ndarray               # (R, R, 3) float32 linear RGB, blended (0 where uncovered)
    weight: np.ndarray               # (R, R) float32: the chosen view's cos weight, 0 = unknown
    covered: np.ndarray              # (R, R) bool
    views: list[dict[str, Any]] = field(default_factory=list)   # per-view texel counts


def irradiance(normals: np.ndarray, sh27: np.ndarray) -> np.ndarray:
    """(..., 3) unit camera-frame normals, 27 SH values (R's 9, G's 9, B's 9) -> (..., 3)
    irradiance of optimize's shading model."""
    from ..render.sh import sh_basis      # numpy, the same numbers as render.deferred's torch twin

    sh = np.asarray(sh27, np.float64).reshape(3, 9).T                            # (9, 3)
    h = sh_basis(np.ascontiguousarray(normals, np.float64))
    return (h @ sh).astype(np.float32)


def low_band_match(image: np.ndarray, valid: np.ndarray, reference: np.ndarray, sigma: float,
                   floor: float = 0.02) -> np.ndarray:
    """``image`` (R, R, 3) with its low spatial frequencies replaced by ``reference``'s:
    image * G(v ref) / G(v image), per channel, G a Gaussian of ``sigma`` texels and v the
    valid texels (R, R) bool (normalised convolution: unseen texels count for neither).

    The multi-view fit's global albedo gets the colour and brightness right over large areas
    (it is fitted to every view at once) but has no detail; one view's de-lit unwrap has the
    detail but its SH shading error, which varies slowly over the face, stays in it. Their
    ratio field keeps the detail and the reference's low band. ``floor`` (linear albedo)
    keeps dark areas from dividing by ~0."""
    import cv2

    v = np.asarray(valid, np.float32)
    cover = floor * cv2.GaussianBlur(v, (0, 0), sigma)[..., None]
    num = cv2.GaussianBlur(np.asarray(reference, np.float32) * v[..., None], (0, 0), sigma) + cover
    den = cv2.GaussianBlur(np.asarray(image, np.float32) * v[..., None], (0, 0), sigma) + cover
    ratio = np.clip(num / np.maximum(den, 1e-12), 0.25, 4.0)
    return np.where(v[..., None] > 0, image * ratio, 0.0).astype(np.float32)


def view_shape(model: MorphableModel, vertices: np.ndarray, expressions: dict[str, float]) -> np.ndarray:
    """The fitted neutral shape (N, 3) plus a view's expression weights {name: w}."""
    if not expressions:
        return vertices
    V = np.asarray(vertices, np.float64).copy()
    for name, w in expressions.items():
        if name not in model.expression_names:
            raise InputError(name, "expression of optimize.json not in the model package")
        V += float(w) * np.asarray(model.expressions[model.expression_names.index(name)], np.float64)
    return V


def delit_unwrap(views_dir: Path, views_doc: dict, optimize_doc: dict, model: MorphableModel,
                 vertices: np.ndarray, resolution: int, min_cos: float = MIN_COS, shadow: float = SHADOW,
                 levels: int = 5, reference: np.ndarray | None = None, low_sigma: float = LOW_SIGMA) -> DelitTexture:
    """Blend the de-lit textures of the views optimize used into a (R, R) albedo.

    vertices: (N, 3) optimize's fitted neutral mesh (model coordinates, model topology).
    reference: (R, R, 3) optimize's global albedo at R; with low_sigma > 0 each view's de-lit
    map takes its low band from it (``low_band_match``, sigma = low_sigma x R texels) before
    the views are blended, so the views agree where they meet.
    """
    return delit_unwraps(views_dir, views_doc, optimize_doc, model, vertices, [resolution], min_cos=min_cos,
                         shadow=shadow, levels=levels, references=[reference], low_sigma=low_sigma)[0]


def delit_unwraps(views_dir: Path, views_doc: dict, optimize_doc: dict, model: MorphableModel,
                  vertices: np.ndarray, resolutions: list[int], min_cos: float = MIN_COS, shadow: float = SHADOW,
                  levels: int = 5, references: list[np.ndarray | None] | None = None,
                  low_sigma: float = LOW_SIGMA) -> list[DelitTexture]:
    """``delit_unwrap`` at several resolutions at once, the same maps as one call each: each
    view's image, z-buffer and landmark hull are made once (they do not depend on R).

    references: per resolution, (R, R, 3) optimize's global albedo at that R or None."""
    references = list(references) if references is not None else [None] * len(resolutions)
    if len(references) != len(resolutions):
        raise ValueError("one reference (or None) per resolution")
    by_key = {(v["group"], int(v["frame"])): v for v in views_doc["views"]}
    used = optimize_doc["views_used"]
    layouts = [T.texel_layout(model.uv, model.triangle_uv, model.face_triangles(), r) for r in resolutions]
    neutral_normals = vertex_normals(vertices, model.triangles)
    neutral = [T.bake_texels(lay, vertices, neutral_normals, model.triangles) for lay in layouts]
    per_res: list[dict[str, list]] = [{"colours": [], "weights": [], "hulls": [], "stats": []} for _ in resolutions]
    for u in used:
        v = by_key.get((u["group"], int(u["frame"])))
        if v is None:
            raise InputError(views_dir / "views.json", f"view {u['group']} frame {u['frame']} of optimize.json is missing")
        expressions = u.get("expressions") or {}
        V = view_shape(model, vertices, expressions)
        normals = vertex_normals(V, model.triangles) if expressions else None
        M = np.asarray(u["model_to_camera"], np.float64).reshape(4, 4)
        R, t = M[:3, :3], M[:3, 3]
        K = Intrinsics.from_json(v["color_intrinsics"])
        img = artefacts.read_image(views_dir / v["color"])
        if img.ndim != 3 or img.shape[0] != K.height or img.shape[1] != K.width:
            raise InputError(views_dir / v["color"], f"image shape {img.shape} does not match its intrinsics")
        lin = srgb_decode_8bit(img[..., :3])
        Vc = V @ R.T + t
        seen_by_camera = T.view_visibility(Vc, model.triangles, K)
        pts2d = np.array([[np.nan, np.nan] if p is None else p for p in v["landmarks"]["points2d"]], np.float64)
        hull = T.hull_mask(pts2d, K)
        for k, (layout, res, ref) in enumerate(zip(layouts, resolutions, references)):
            P, N = T.bake_texels(layout, V, normals, model.triangles) if expressions else neutral[k]
            Pc, Nc = P @ R.T + t, N @ R.T
            col, w, pix = T.unwrap_view(Vc, None, model.triangles, layout, lin, K, texels=(Pc, Nc),
                                        visibility=seen_by_camera)
            delit, w, stat = _delight_view(col, w, Nc, u["sh"], min_cos, shadow)
            if ref is not None and low_sigma > 0 and (w > 0).any():
                delit = low_band_match(delit, w > 0, ref, low_sigma * res)
            acc = per_res[k]
            acc["hulls"].append(T.sample_mask(hull, pix))
            acc["colours"].append(delit), acc["weights"].append(w)
            acc["stats"].append({"group": u["group"], "frame": int(u["frame"]), **stat})
    names = [u["group"] for u in used]
    front = names.index("front") if "front" in names else 0
    return [_blend(acc, layout, front, levels) for acc, layout in zip(per_res, layouts)]


def _delight_view(col: np.ndarray, w: np.ndarray, Nc: np.ndarray, sh27, min_cos: float, shadow: float
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One view's unwrapped colour (R, R, 3) and cos weight (R, R), texel normals Nc (R, R, 3)
    in its camera -> de-lit map, the weight with grazing, shadowed and implausible texels
    dropped (0), and the texel counts."""
    n = Nc / np.maximum(np.linalg.norm(Nc, axis=-1, keepdims=True), 1e-12)
    irr = irradiance(n, sh27)
    seen = w > 0
    # per channel: optimize's SH can make one channel's irradiance small or even negative
    # on some normals while the luminance looks fine (seen on a held-out head)
    median = np.median(irr[seen], axis=0) if seen.any() else np.ones(3, np.float32)
    grazing = seen & (w < min_cos)
    shadowed = seen & ~grazing & (irr < shadow * median).any(axis=-1)
    delit = col / np.maximum(irr, 1e-3)
    implausible = seen & ~grazing & ~shadowed & (delit > 1.2).any(axis=-1)    # no diffuse albedo is > 1
    w = np.where(grazing | shadowed | implausible, 0.0, w).astype(np.float32)
    delit = np.where((w > 0)[..., None], delit, 0.0).astype(np.float32)
    return delit, w, {"texels_seen": int(seen.sum()), "dropped_grazing": int(grazing.sum()),
                      "dropped_shadow": int(shadowed.sum()), "dropped_implausible": int(implausible.sum()),
                      "median_irradiance": float(luminance(median))}


def _blend(acc: dict[str, list], layout: T.TexelLayout, front: int, levels: int) -> DelitTexture:
    """The views' de-lit maps of one resolution assigned (``view_masks``) and pyramid-blended."""
    weights = acc["weights"]
    masks = T.view_masks(weights, acc["hulls"], front=front)
    blend, covered = T.pyramid_blend(acc["colours"], masks, levels=levels)
    covered &= layout.mask
    weight = np.where(covered, (masks * np.stack(weights)).sum(0), 0.0).astype(np.float32)
    for s, m in zip(acc["stats"], masks):
        s["texels_used"] = int((m > 0).sum())
    return DelitTexture(np.where(covered[..., None], np.clip(blend, 0.0, 1.0), 0.0).astype(np.float32),
                        weight, covered, acc["stats"])
