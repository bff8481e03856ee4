"""head-textures: the completed head's UV tiles and materials from the face maps
(``textures.json``, ``textures/``; format in ``data_schema/head-textures.v1.schema.json``).

Tile 0 is the face map of refine-maps (or regional-fit); tile 1 (scalp, neck, ears) is the
head model's template recoloured to the face's skin and matched to tile 0 along their seam;
the eyes are painted with complete-head's iris; teeth, gums, lacrimals and lashes come from
the templates. A stage of its own so that complete-head's geometry, the rig and the hair
need not wait for the face maps."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..color import srgb_decode_8bit, srgb_encode
from ..errors import InputError
from ..model import package
from ..parallel import one_blas_thread
from . import HEAD_FORMAT, textures
from .model import load as load_head_model
from .templates import LASH_TILE

FORMAT = "hifihead.head-textures/1"
MAPS_NAMES = (("albedo", "normal"), ("albedo_2048", "normal_2048"))
MIN_MAP_PX = 16
MATERIALS = (  # name, tile, parts (those with triangles in the tile), alpha mode, own maps
    ("skin", 0, ("face",), "OPAQUE"),
    # ICT's eye parts use tile 0's UV space over the face's charts: maps of their own
    ("eyes", 0, ("eyeball_left", "eyeball_right"), "OPAQUE", "eyes"),
    ("eye_occlusion", 0, ("eye_occlusion_left", "eye_occlusion_right"), "BLEND", "eye_occlusion"),
    ("eye_blend", 0, ("eye_blend_left", "eye_blend_right"), "BLEND", "eye_blend"),
    ("head", 1, ("face", "head_neck", "mouth_socket", "eye_socket_left", "eye_socket_right"), "OPAQUE"),
    ("gums_tongue", 2, ("gums_tongue",), "OPAQUE"),
    ("teeth", 3, ("teeth",), "OPAQUE"),
    ("lacrimal_left", 4, ("lacrimal_left",), "OPAQUE"),
    ("lacrimal_right", 5, ("lacrimal_right",), "OPAQUE"),
    ("eyelashes", 6, ("eyelashes_left", "eyelashes_right"), "MASK"),
)


@dataclass
class Maps:
    """albedo: (R, R, 3) float32 linear tile-0 albedo; normal: (R, R, 3) unit tangent-space
    normals, or None when the folder's normal PNG is used as it is; albedo_png, normal_png:
    the folder's own full-size PNGs (copied into textures/, not re-encoded), or None."""

    albedo: np.ndarray
    normal: np.ndarray | None
    albedo_png: Path | None
    normal_png: Path | None


def _same_size_png(path: Path, size: int) -> Path | None:
    if not path.is_file():
        return None
    try:
        h, w = artefacts.encoded_image_size(path.read_bytes(), path)
    except InputError:
        return None
    return path if (h, w) == (size, size) else None


def find_maps(maps: Path) -> Maps:
    """The tile-0 maps of a refine-maps (albedo, normal) or regional-fit (albedo_2048,
    normal_2048) folder. Sizes come from the EXR headers; where the folder's sRGB / (n+1)/2
    PNGs are full size they are used (what a renderer will sample, and 4x faster to decode
    than the float EXRs), else the EXRs are read."""
    if not maps.is_dir():
        raise InputError(maps, "maps folder not found (a refine-maps or regional-fit folder)")
    for a, n in MAPS_NAMES:
        if (maps / f"{a}.exr").is_file() and (maps / f"{n}.exr").is_file():
            shapes = {name: artefacts.exr_shape(maps / f"{name}.exr") for name in (a, n)}
            for name, (h, w, c) in shapes.items():
                if c < 3 or h != w or h < MIN_MAP_PX:
                    raise InputError(maps / f"{name}.exr",
                                     f"expected a square RGB map of at least {MIN_MAP_PX} px, got {h}x{w}x{c}")
            r = shapes[a][0]
            if shapes[n][0] != r:
                raise InputError(maps / f"{n}.exr", f"normal map is {shapes[n][0]} px, the albedo {r} px")
            albedo_png, normal_png = _same_size_png(maps / f"{a}.png", r), _same_size_png(maps / f"{n}.png", r)
            if albedo_png is not None:
                albedo = srgb_decode_8bit(artefacts.read_image(albedo_png)[..., :3])
            else:
                albedo = np.clip(artefacts.read_exr(maps / f"{a}.exr")[..., :3], 0, 1).astype(np.float32)
            normal = None
            if normal_png is None:
                normal = artefacts.read_exr(maps / f"{n}.exr")[..., :3].astype(np.float32)
                normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
            return Maps(albedo, normal, albedo_png, normal_png)
    raise InputError(maps, "no albedo.exr + normal.exr (refine-maps) nor albedo_2048.exr + normal_2048.exr "
                           "(regional-fit) in the folder")


def read_iris(head_dir: Path) -> tuple[np.ndarray, float]:
    """(linear RGB (3,), angular radius in degrees on the mean eyeball) of complete-head's
    iris (head.json, checked against its schema)."""
    if not head_dir.is_dir():
        raise InputError(head_dir, "head folder not found (run 'hifihead complete-head' first)")
    iris = artefacts.read_json(head_dir / "head.json", HEAD_FORMAT)["iris"]
    colour, degrees = np.asarray(iris["colour_linear"], np.float64), float(iris["angular_radius_deg"])
    if not (np.isfinite(colour).all() and np.isfinite(degrees)):
        raise InputError(head_dir / "head.json", "iris colour_linear and angular_radius_deg must be finite")
    return colour, degrees


def _png(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def run(head_dir: Path, maps_dir: Path, out: Path, model_dir: Path, head_model_dir: Path) -> dict[str, Any]:
    """Make every tile and write OUT; returns textures.json's document."""
    with one_blas_thread():         # texel products: OpenBLAS threads only spin
        return _run(head_dir, maps_dir, out, model_dir, head_model_dir)


def _run(head_dir: Path, maps_dir: Path, out: Path, model_dir: Path, head_model_dir: Path) -> dict[str, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    iris_rgb, iris_deg = read_iris(head_dir)
    maps = find_maps(maps_dir)
    model = package.load(model_dir)
    head_model = load_head_model(head_model_dir, model)
    timings["read_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    tiles = textures.make_tiles(model, head_model.templates, maps.albedo, maps.normal, iris_rgb, iris_deg)
    timings["tiles_s"] = time.perf_counter() - t

    t = time.perf_counter()
    with artefacts.atomic_dir(out) as tmp:
        (tmp / "textures").mkdir()
        materials = []
        written = set()
        own = {"eyes": tiles.eyes, "eye_occlusion": tiles.eye_occlusion,
               # the blend shell softens the eyeball / lid contact: half-transparent skin
               "eye_blend": np.concatenate([np.broadcast_to(0.6 * tiles.skin_rgb, (8, 8, 3)),
                                            np.full((8, 8, 1), 0.5)], axis=-1)}
        flat = (textures.flat_normal() + 1) * 0.5
        copies = {"textures/tile0_albedo.png": maps.albedo_png, "textures/tile0_normal.png": maps.normal_png}
        for name, tile, parts, alpha, *own_maps in MATERIALS:
            a, n = f"textures/tile{tile}_albedo.png", f"textures/tile{tile}_normal.png"
            if own_maps:
                a, n = f"textures/{own_maps[0]}_albedo.png", f"textures/{own_maps[0]}_normal.png"
                img = own[own_maps[0]]
                rgb = srgb_encode(img[..., :3])
                artefacts.write_image(tmp / a, _png(np.concatenate([rgb, img[..., 3:]], axis=-1)))
                artefacts.write_image(tmp / n, _png(flat))
            elif tile not in written:
                if copies.get(a):
                    shutil.copyfile(copies[a], tmp / a)          # the maps' own sRGB preview at full size
                else:
                    rgb = srgb_encode(tiles.albedo[tile])
                    if tile == LASH_TILE:
                        rgb = np.concatenate([rgb, tiles.lash_alpha[..., None]], axis=-1)
                    artefacts.write_image(tmp / a, _png(rgb))
                if copies.get(n):
                    shutil.copyfile(copies[n], tmp / n)
                else:
                    artefacts.write_image(tmp / n, _png((tiles.normal[tile] + 1) * 0.5))
                written.add(tile)
            materials.append({"name": name, "parts": list(parts), "tile": tile, "albedo": a, "normal": n, "alpha": alpha})
        doc = {
            "model": str(model_dir), "head_model": str(head_model_dir),
            "inputs": {"head": str(head_dir), "maps": str(maps_dir)},
            "materials": materials,
            "skin_rgb_linear": [float(c) for c in tiles.skin_rgb],
            "metrics": {"texture_seam_max_8bit": tiles.seam_max_8bit},
            "files": {"textures": "textures/"},
        }
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        timings["total_cpu_s"] = time.process_time() - c0      # comparable on a loaded machine
        doc["timings"] = timings
        artefacts.write_json(tmp / "textures.json", doc, FORMAT)
    return doc
