"""UV-tile templates of a population for the tiles beyond the face map (ICT tiles 1-6).

The population (``hifihead synth heads``) paints tile 0 only; every other part has one
linear colour per subject (``params.json`` ``part_colors``). A template tile is the
population's geometric-mean colour of each part covering it, with skin-scale mottling on the
skin parts (the population's mean mottling amplitude, seeded) so a colour-transferred tile
is not flat; tile 6 (eyelashes) adds a coverage map of tapered strands. Every map follows
``render.uv``'s texel convention and is padded beyond its charts with the nearest chart texel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model.package import MorphableModel
from ..render.uv import bake_vertex_attribute, nearest_inside_approx, uv_rasterize_numpy
from ..synth import relief
from .textures import distance_to_face, uv_tables

TILES = (1, 2, 3, 4, 5, 6)
SKIN_PARTS = ("face", "head_neck", "eye_socket_left", "eye_socket_right")
LASH_TILE = 6
STRANDS_PER_LID = 90


def tile_raster(model: MorphableModel, tile: int, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(triangle id (R, R) int32 into model.triangles, -1 off the charts; barycentric (R, R, 3))."""
    return uv_rasterize_numpy(model.uv, model.triangle_uv, resolution, tile)


def population_colours(population: Path, subjects: list[str]) -> tuple[dict[str, np.ndarray], float]:
    """Geometric-mean linear colour (3,) per part over the subjects, and the mean mottling."""
    logs: dict[str, list[np.ndarray]] = {}
    mottling = []
    for s in subjects:
        p = artefacts.read_json(population / s / "params.json")
        for part, rgb in p["part_colors"].items():
            logs.setdefault(part, []).append(np.log(np.maximum(np.asarray(rgb, np.float64), 1e-4)))
        mottling.append(float(p["skin"]["mottling"]))
    if not logs:
        raise InputError(population, "no subject has part_colors in its params.json")
    return {k: np.exp(np.mean(v, axis=0)) for k, v in logs.items()}, float(np.mean(mottling))


def lash_coverage(model: MorphableModel, tri_id: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(R, R) float32 coverage of tile 6: STRANDS_PER_LID thin strands per lash card, along
    the direction away from the lid, tapering from root to tip. Strands are laid out from
    the geometry (distance from the lid, angle around the eye), not from ICT's UV layout."""
    alpha = np.zeros(tri_id.shape, np.float32)
    for side in ("left", "right"):
        idx = np.asarray(model.vertex_sets[f"eyelashes_{side}"])
        p = model.mean[idx].astype(np.float64)
        # root distance: to the nearest face vertex, normalised per card to 0 (root) .. 1 (tip)
        d = distance_to_face(model, idx)
        t = np.zeros(model.n_vertices)
        t[idx] = (d - d.min()) / max(np.ptp(d), 1e-9)
        c = p.mean(0)
        along = np.zeros(model.n_vertices)
        along[idx] = np.arctan2(p[:, 1] - c[1] + 0.01, p[:, 0] - c[0]) * STRANDS_PER_LID / np.pi
        tris = np.isin(model.triangles, idx).all(1)
        mask = (tri_id >= 0) & tris[np.maximum(tri_id, 0)]
        tt = bake_vertex_attribute(t, model.triangles, tri_id, bary)
        aa = bake_vertex_attribute(along, model.triangles, tri_id, bary)
        width = 0.32 * (1 - 0.8 * tt)                                  # strands thin out to the tip
        strand = np.clip(1 - np.abs(aa - np.round(aa)) / np.maximum(width, 1e-3), 0, 1)
        alpha = np.where(mask, np.maximum(alpha, strand * (1 - 0.5 * tt)), alpha)
    return alpha.astype(np.float32)


def build_templates(model: MorphableModel, population: Path, subjects: list[str], resolution: int,
                    seed: int = 0) -> dict[str, np.ndarray]:
    """Template maps per tile: 'tile<k>' (R, R, 3) float32 linear albedo, and 'tile6_alpha'."""
    colours, mottling = population_colours(population, subjects)
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for tile in TILES:
        tri_id, bary = tile_raster(model, tile, resolution)
        inside = tri_id >= 0
        part = np.where(inside, model.triangle_part[np.maximum(tri_id, 0)], -1)
        img = np.zeros((resolution, resolution, 3), np.float32)
        for p, name in enumerate(model.part_names):
            if name in colours:
                img[part == p] = colours[name]
        skin = np.isin(part, [model.part_names.index(n) for n in SKIN_PARTS])
        if skin.any():
            noise = relief.fractal_noise(rng, img.shape[:2], resolution / 24)
            img[skin] *= np.exp(mottling * noise[skin])[:, None]
        if inside.any():
            rows, cols = nearest_inside_approx(inside)
            img = img[rows, cols]
        out[f"tile{tile}"] = img
        if tile == LASH_TILE:
            out["tile6_alpha"] = lash_coverage(model, tri_id, bary)
    out.update(uv_tables(model, resolution))
    return out
