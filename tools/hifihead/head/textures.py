"""The head's UV tiles: tile 0 from the face maps (refine-maps or regional-fit), maps of
their own for the eyeballs and eye occlusion (ICT lays them over tile 0's face), tiles 1-6 from the head model's population templates colour-matched to the
face's skin, and no colour step where tile 0 meets tile 1.

Colour matching is Reinhard et al.'s transfer ("Color Transfer between Images", 2001): mean
and standard deviation per channel in the decorrelated l-alpha-beta space, from the
template's skin texels to the face map's plain-skin texels (outside the nose, mouth and
eye/brow regions). The seam: a vertex on the tile-0/tile-1 border has one UV in each map;
the tile-1 map gets a smooth per-vertex correction (a screened-Laplacian extension, over the
mesh, of the colour difference at those vertices, decaying within ~2 cm) so both maps give
it the same colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..color import luminance, srgb_encode
from ..model.package import MorphableModel
from ..render.uv import bake_vertex_attribute, nearest_inside_approx, uv_rasterize_numpy, uv_to_pixel
from ..synth.parts import EyeParams, eye_pattern

_RGB2LMS = np.array([[0.3811, 0.5783, 0.0402], [0.1967, 0.7244, 0.0782], [0.0241, 0.1288, 0.8444]])
_LMS2LAB = np.diag([1 / np.sqrt(3), 1 / np.sqrt(6), 1 / np.sqrt(2)]) @ np.array([[1, 1, 1], [1, 1, -2], [1, -1, 0]])
EYE_MAP_PX = 256               # eyeball and eye-occlusion maps
SKIN_STATS_PX = 256            # face-map resolution the skin statistics are taken at
MAX_GAIN = 1.5                 # bound of Reinhard's per-channel std ratio
SEAM_SCREENING = 0.05          # screened Laplacian: correction decays over ~1/sqrt(this) rings
EYE_DEFAULTS = dict(pupil_fraction=0.38, streaks=0.25, limbal_ring=0.5, streak_phase=(0.0, 0.0),
                    sclera_rgb=(0.66, 0.62, 0.57))


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB (..., 3) -> Reinhard's l-alpha-beta (..., 3)."""
    x = np.ascontiguousarray(rgb, np.float32).reshape(-1, 1, 3)
    lms = cv2.log(np.maximum(cv2.transform(x, _RGB2LMS.astype(np.float32)), 1e-6)) / np.float32(np.log(10))
    return cv2.transform(lms, _LMS2LAB.astype(np.float32)).reshape(np.shape(rgb))


def lab_to_rgb(lab: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(lab, np.float32).reshape(-1, 1, 3)
    lms = cv2.exp(cv2.transform(x, np.linalg.inv(_LMS2LAB).astype(np.float32)) * np.float32(np.log(10)))
    return cv2.transform(lms, np.linalg.inv(_RGB2LMS).astype(np.float32)).reshape(np.shape(lab))


def reinhard(img: np.ndarray, src_pixels: np.ndarray, dst_pixels: np.ndarray) -> np.ndarray:
    """Transfer (R, R, 3) linear ``img`` so its ``src_pixels`` (P, 3) statistics become those
    of ``dst_pixels`` (Q, 3)."""
    s, d = rgb_to_lab(src_pixels), rgb_to_lab(dst_pixels)
    # the template's skin is smoother than a face map (no pores, brows, freckles): an
    # unbounded ratio would blow its mottling and its non-skin parts up
    gain = np.clip(d.std(0) / np.maximum(s.std(0), 1e-6), 1 / MAX_GAIN, MAX_GAIN)
    out = (rgb_to_lab(img) - s.mean(0)) * gain + d.mean(0)
    return np.clip(lab_to_rgb(out), 0, 1).astype(np.float32)




def _raster(model: MorphableModel, triangles: np.ndarray, resolution: int, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """(triangle id (R, R) int32 into model.triangles, -1 off; barycentric (R, R, 3) float32)
    of the given triangles (F',) in ``tile``."""
    local, bary = uv_rasterize_numpy(model.uv, model.triangle_uv[triangles], resolution, tile)
    return np.where(local >= 0, triangles[np.maximum(local, 0)], -1).astype(np.int32), bary


def distance_to_face(model: MorphableModel, idx: np.ndarray) -> np.ndarray:
    """(len(idx),) distance (m) of mean-shape vertices to the nearest face vertex within 3 cm
    of their centroid: how far a lash or occlusion vertex lies from the lid it grows from."""
    p = model.mean[idx].astype(np.float64)
    face = model.mean[np.asarray(model.vertex_sets["face"])].astype(np.float64)
    near = face[np.linalg.norm(face - p.mean(0), axis=1) < 0.03]
    return np.sqrt(((p[:, None] - near[None]) ** 2).sum(-1)).min(1)


def uv_tables(model: MorphableModel, tile1_resolution: int) -> dict[str, np.ndarray]:
    """The UV-space data the tiles need, which depend on the topology only (a head model
    stores them; rasterising would take most of the stage's time):

    face_plain, face_eyes: (S, S) bool at SKIN_STATS_PX: tile-0 texels of plain skin (region
        A outside nose, mouth and eyes) and of the eye/brow regions;
    eyes_position (E, E, 3) float32 mean-shape position on the left eyeball's outer shell
        (both eyes share one UV layout), eyes_inside (E, E) bool, at EYE_MAP_PX;
    occlusion_alpha (E, E) float32: the occlusion shell's coverage, 1 at the lid margin
        falling to 0 on the eyeball (its soft contact shadow);
    tile1_triangle (R, R) int32, tile1_bary (R, R, 3) float32: tile 1's rasterisation."""
    part = lambda name: np.flatnonzero(model.triangle_part == model.part_names.index(name))  # noqa: E731
    out = {}
    tri, bary = _raster(model, model.face_triangles(), SKIN_STATS_PX, 0)
    w = {k: bake_vertex_attribute(model.regions[k], model.triangles, tri, bary) for k in ("face_A", "nose", "mouth", "eyes")}
    out["face_plain"] = (tri >= 0) & (w["face_A"] > 0.99) & (w["nose"] < 0.01) & (w["mouth"] < 0.01) & (w["eyes"] < 0.01)
    out["face_eyes"] = (tri >= 0) & (w["eyes"] > 0.5)
    ball = part("eyeball_left")
    # the outer shell (cornea and wet layer, vertex set sclera_*): ICT draws it transparent
    # over the inner one, but their UVs overlap, so one map serves only one of them; opaque
    # materials show the outer shell, so the map is painted for it
    outer = ball[np.isin(model.triangles[ball], np.asarray(model.vertex_sets["sclera_left"])).all(1)]
    tri, bary = _raster(model, outer, EYE_MAP_PX, 0)
    rows, cols = nearest_inside_approx(tri >= 0)
    out["eyes_position"] = bake_vertex_attribute(model.mean, model.triangles, tri, bary)[rows, cols]
    out["eyes_inside"] = tri >= 0
    occ = np.asarray(model.vertex_sets["eye_occlusion_left"])
    d = distance_to_face(model, occ)
    alpha_v = np.zeros(model.n_vertices)
    alpha_v[occ] = 1 - (d - d.min()) / max(np.ptp(d), 1e-9)
    tri, bary = _raster(model, part("eye_occlusion_left"), EYE_MAP_PX, 0)
    out["occlusion_alpha"] = np.clip(bake_vertex_attribute(alpha_v, model.triangles, tri, bary), 0, 1) ** 1.5
    tile1 = np.flatnonzero(np.floor(model.uv[model.triangle_uv, 0].mean(1)) == 1)
    out["tile1_triangle"], out["tile1_bary"] = _raster(model, tile1, tile1_resolution, 1)
    return out


def _part_mask(model: MorphableModel, tri_id: np.ndarray, parts: list[str]) -> np.ndarray:
    ids = [model.part_names.index(p) for p in parts]
    return (tri_id >= 0) & np.isin(model.triangle_part[np.maximum(tri_id, 0)], ids)


def face_skin_pixels(albedo: np.ndarray, tables: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(plain skin texels (P, 3), brow/lash-dark texels (Q, 3)) of a face map (R, R, 3):
    face-region texels outside the nose, mouth and eye regions; the darkest 5 % of the eye
    regions (the brows) give the lash colour."""
    small = cv2.resize(albedo, (SKIN_STATS_PX, SKIN_STATS_PX), interpolation=cv2.INTER_AREA)
    eyes = small[tables["face_eyes"]]
    lum = luminance(eyes)
    dark = eyes[lum <= np.percentile(lum, 5)] if len(eyes) else small[tables["face_plain"]]
    return small[tables["face_plain"]], dark


@dataclass
class Tiles:
    """albedo, normal: tile -> (R, R, 3) float32 (linear; unit tangent-space); lash_alpha
    (R, R); seam_max_8bit: largest sRGB 8-bit difference between the tile-0 and tile-1 colours
    of the vertices on their border, after the correction (and before it)."""

    albedo: dict[int, np.ndarray]
    normal: dict[int, np.ndarray]
    lash_alpha: np.ndarray
    eyes: np.ndarray                # (E, E, 3) eyeball albedo, tile-0 UV space
    eye_occlusion: np.ndarray       # (E, E, 4) RGBA, tile-0 UV space
    skin_rgb: np.ndarray            # (3,) mean plain-skin albedo of the face map
    seam_max_8bit: dict[str, float]


def _eye_axis(model: MorphableModel, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), unit optical axis (3,)) of a mean-shape eyeball (as synth.parts)."""
    p = model.mean[np.asarray(model.vertex_sets[f"eyeball_{side}"])].astype(np.float64)
    centre = np.linalg.lstsq(np.c_[2 * p, np.ones(len(p))], (p ** 2).sum(1), rcond=None)[0][:3]
    outer = model.mean[model.vertex_sets[f"sclera_{side}"]].astype(np.float64)
    apex = outer[np.argmax(outer[:, 2])]
    return centre, (apex - centre) / np.linalg.norm(apex - centre)


def eye_maps(model: MorphableModel, tables: dict[str, np.ndarray], iris_rgb: np.ndarray, iris_degrees: float,
             skin_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(eyeball albedo (E, E, 3), eye-occlusion RGBA (E, E, 4)), linear, in tile 0's UV space.

    ICT lays the eyeballs and the occlusion shells over the whole of tile 0, on top of the
    face's charts, so they get maps of their own. Eyeball: an iris of ``iris_rgb`` (angular
    radius ``iris_degrees`` on the mean eyeball, both shells) over sclera, by the angle from
    the optical axis (``synth.parts.eye_pattern``). Occlusion: darkened skin, opaque at the
    lid margin fading to clear on the eyeball (its soft contact shadow)."""
    eye = EyeParams(iris_name="measured", iris_rgb=tuple(float(c) for c in iris_rgb), **EYE_DEFAULTS)
    centre, axis = _eye_axis(model, "left")
    pos = tables["eyes_position"]
    ball = eye_pattern(pos.reshape(-1, 3) - centre, axis, eye, iris_degrees).reshape(pos.shape).astype(np.float32)
    alpha = tables["occlusion_alpha"]
    occlusion = np.concatenate([np.broadcast_to(0.35 * skin_rgb, alpha.shape + (3,)), alpha[..., None]], axis=-1)
    return ball, occlusion.astype(np.float32)


def sample(img: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples (P, C) of an image (H, W, C) at pixel coordinates px (P, 2) (x, y)."""
    n = len(px)
    width = 1024
    rows = -(-n // width)
    grid = np.zeros((rows * width, 2), np.float32)
    grid[:n] = px
    grid = grid.reshape(rows, width, 2)
    out = cv2.remap(img, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * width, -1)[:n]


def _vertex_colour(img: np.ndarray, model: MorphableModel, tile: int, tris: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) bilinear colour of each vertex at its corners' UVs in ``tile`` among ``tris``
    (mean over corners), NaN for vertices without one."""
    corners = model.triangle_uv[tris].ravel()
    verts = model.triangles[tris].ravel()
    px = uv_to_pixel(model.uv[corners], img.shape[0], tile).astype(np.float32)
    col = sample(img, px)
    acc = np.stack([np.bincount(verts, col[:, k], minlength=n) for k in range(3)], axis=1)
    cnt = np.bincount(verts, minlength=n)
    return np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], np.nan)


def screened_extension(triangles: np.ndarray, fixed: np.ndarray, values: np.ndarray, screening: float,
                       tol: float = 1e-12) -> np.ndarray:
    """``values`` (n, C) kept at the ``fixed`` (n,) bool vertices and, at the triangles' other
    vertices, the solution of the screened Laplace equation (L + screening I) x = 0 (L the
    uniform graph Laplacian of the triangles' edges) with the fixed values as boundary
    conditions; vertices of no triangle keep their values. Conjugate gradients with the
    diagonal as preconditioner, to a relative residual of ``tol`` per column: the system is
    well conditioned (the screening bounds its smallest eigenvalue), ~150 steps for the head's
    4,653 free seam-side vertices, and numpy alone (no scipy import in head-textures)."""
    n = len(values)
    t = np.asarray(triangles, np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    lo, hi = e.min(axis=1), e.max(axis=1)
    key = np.unique(lo * n + hi)                                 # undirected edges, once each
    a, b = np.concatenate([key // n, key % n]), np.concatenate([key % n, key // n])   # both directions
    degree = np.bincount(a, minlength=n).astype(np.float64)
    free = np.zeros(n, bool)
    free[t.ravel()] = True
    free &= ~np.asarray(fixed, bool)
    out = np.array(values, np.float64, copy=True)
    idx = np.flatnonzero(free)
    if not len(idx):
        return out
    pos = np.full(n, -1)
    pos[idx] = np.arange(len(idx))
    m, k = len(idx), out.shape[1]

    def flat(i: np.ndarray) -> np.ndarray:                       # entry (i, c) of a C-order (., k) array
        return (i[:, None] * k + np.arange(k)).ravel()

    inner = free[a] & free[b]                                    # free -> free: the system's off-diagonal
    rows, srcs = flat(pos[a[inner]]), flat(pos[b[inner]])
    to_fixed = free[a] & ~free[b]                                # free -> fixed: the right-hand side
    rhs = np.bincount(flat(pos[a[to_fixed]]), out.ravel()[flat(b[to_fixed])], minlength=m * k).reshape(m, k)
    diag = degree[idx] + screening

    def apply(x):                                                # (L + screening I) restricted to the free
        return diag[:, None] * x - np.bincount(rows, x.ravel()[srcs], minlength=m * k).reshape(m, k)

    x = np.zeros_like(rhs)
    r = rhs.copy()
    z = r / diag[:, None]
    p = z.copy()
    rz = (r * z).sum(axis=0)
    bound = tol * np.linalg.norm(rhs, axis=0)
    for _ in range(10 * len(idx)):
        if (np.linalg.norm(r, axis=0) <= bound).all():
            break
        q = apply(p)
        pq = (p * q).sum(axis=0)
        step = rz / np.where(pq > 0, pq, 1.0)                   # a converged column stays put
        x += step * p
        r -= step * q
        z = r / diag[:, None]
        rz, rz_old = (r * z).sum(axis=0), rz
        p = z + (rz / np.where(rz_old > 0, rz_old, 1.0)) * p
    out[idx] = x
    return out


def match_seam(model: MorphableModel, tables: dict[str, np.ndarray], tile0: np.ndarray, tile1: np.ndarray
               ) -> tuple[np.ndarray, dict[str, float]]:
    """Tile 1 corrected so every vertex with UVs in both tiles gets tile 0's colour from it."""
    n = model.n_vertices
    in0 = np.floor(model.uv[model.triangle_uv, 0].mean(1)) == 0
    in1 = np.floor(model.uv[model.triangle_uv, 0].mean(1)) == 1
    # tile 0's face meets tile 1's head and neck, and (at the inner lips and lid rims) the
    # mouth and eye sockets: every tile-1 part takes part
    face = model.triangle_part == model.part_names.index("face")
    t0, t1 = np.flatnonzero(in0 & face), np.flatnonzero(in1)
    c0 = _vertex_colour(tile0, model, 0, t0, n)
    c1 = _vertex_colour(tile1, model, 1, t1, n)
    seam = ~np.isnan(c0[:, 0]) & ~np.isnan(c1[:, 0])
    delta = np.zeros((n, 3))
    delta[seam] = c0[seam] - c1[seam]
    delta = screened_extension(model.triangles[t1], seam, delta, SEAM_SCREENING)
    tri_id, bary = tables["tile1_triangle"], tables["tile1_bary"]
    corr = bake_vertex_attribute(delta, model.triangles, tri_id, bary)
    out = np.clip(tile1 + corr, 0, 1).astype(np.float32)
    # pad the corrected charts again so sampling at chart borders reads chart texels
    inside = tri_id >= 0
    rows, cols = nearest_inside_approx(inside)
    out = np.where(inside[..., None], out, out[rows, cols])

    # skin seam (face | head_neck) and the rest (inner lips, lid rims: thin tile-1 strips)
    neck = np.zeros(n, bool)
    neck[model.triangles[model.triangle_part == model.part_names.index("head_neck")]] = True

    def worst(img1, sel):
        c1b = _vertex_colour(img1, model, 1, t1, n)
        e = np.abs(srgb_encode(c0[sel]) - srgb_encode(c1b[sel])) * 255
        return float(e.max()) if len(e) else 0.0
    return out, {"skin_before": worst(tile1, seam & neck), "skin": worst(out, seam & neck),
                 "sockets_before": worst(tile1, seam & ~neck), "sockets": worst(out, seam & ~neck)}

def flat_normal(size: int = 8) -> np.ndarray:
    """A constant tangent-space normal map (size, size, 3): (0, 0, 1) everywhere (a map's
    size need not match its albedo's)."""
    return np.broadcast_to(np.array([0, 0, 1], np.float32), (size, size, 3)).copy()


def make_tiles(model: MorphableModel, templates: dict[str, np.ndarray], albedo0: np.ndarray, normal0: np.ndarray | None,
               iris_rgb: np.ndarray, iris_degrees: float) -> Tiles:
    """All tiles of the completed head (tile 0 at the face maps' resolution, 1-6 at the
    templates')."""
    t1 = templates["tile1"]
    tables = templates if "tile1_triangle" in templates else uv_tables(model, t1.shape[0])
    skin, dark = face_skin_pixels(albedo0, tables)
    skin_mean = skin.mean(0)
    tile0 = albedo0
    eyes, occlusion = eye_maps(model, tables, iris_rgb, iris_degrees, skin_mean)
    src = t1[_part_mask(model, tables["tile1_triangle"], ["head_neck"])]
    tile1, seam = match_seam(model, tables, tile0, reinhard(t1, src, skin))
    albedo = {0: tile0, 1: tile1}
    for k in (2, 3, 4, 5):
        albedo[k] = templates[f"tile{k}"].astype(np.float32)
    lash = np.median(dark, axis=0) if len(dark) else templates["tile6"].reshape(-1, 3).mean(0)
    albedo[6] = np.broadcast_to(lash.astype(np.float32), templates["tile6"].shape).copy()
    normal = {0: flat_normal() if normal0 is None else normal0.astype(np.float32), **{k: flat_normal() for k in range(1, 7)}}
    return Tiles(albedo=albedo, normal=normal, lash_alpha=templates["tile6_alpha"], eyes=eyes,
                 eye_occlusion=occlusion, skin_rgb=skin_mean, seam_max_8bit=seam)
