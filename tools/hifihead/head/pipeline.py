"""complete-head: the fitted face of optimize -> a full head with eyes, teeth and all UV
tiles (``head.json``, ``head.ply``, ``textures/``; format in /work/contract.md and
``data_schema/head.v1.schema.json``)."""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..color import srgb_decode, srgb_encode
from ..errors import InputError
from ..model import package
from ..parallel import one_blas_thread
from . import accessories, complete, iris, textures
from .model import load as load_head_model
from .templates import LASH_TILE

FORMAT = "hifihead.head/1"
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
class Settings:
    """ridge: head-model regression prior (1 = a 1 mm residual weighs one std of a mode);
    back_weight: weight of the reference back head on B relative to the face on D."""

    ridge: float = 3.0
    back_weight: float = 0.0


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
                albedo = srgb_decode(artefacts.read_image(albedo_png)[..., :3].astype(np.float32) / 255)
            else:
                albedo = np.clip(artefacts.read_exr(maps / f"{a}.exr")[..., :3], 0, 1).astype(np.float32)
            normal = None
            if normal_png is None:
                normal = artefacts.read_exr(maps / f"{n}.exr")[..., :3].astype(np.float32)
                normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
            return Maps(albedo, normal, albedo_png, normal_png)
    raise InputError(maps, "no albedo.exr + normal.exr (refine-maps) nor albedo_2048.exr + normal_2048.exr "
                           "(regional-fit) in the folder")


def _reference_view(views_dir: Path, vdoc: dict, odoc: dict) -> tuple[dict, dict]:
    """(views.json entry, optimize views_used entry) of optimize's reference (front) view."""
    ref = odoc["reference"]
    used = [u for u in odoc["views_used"] if u["group"] == ref["group"] and int(u["frame"]) == int(ref["frame"])]
    view = [v for v in vdoc["views"] if v["group"] == ref["group"] and int(v["frame"]) == int(ref["frame"])]
    if not used or not view:
        raise InputError(views_dir / "views.json", f"optimize's reference view {ref['group']}/{ref['frame']} is not in it")
    return view[0], used[0]


def _read(path: Path, format_name: str) -> dict:
    doc = artefacts.read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != format_name:
        raise InputError(path, f"expected format {format_name!r}")
    return doc


def _png(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def run(views_dir: Path, optimize_dir: Path, maps_dir: Path, out: Path, model_dir: Path, head_dir: Path,
        settings: Settings = Settings()) -> dict[str, Any]:
    """Complete the head and write OUT; returns head.json's document."""
    with one_blas_thread():         # (N, 3) vertex and texel products: OpenBLAS threads only spin
        return _run(views_dir, optimize_dir, maps_dir, out, model_dir, head_dir, settings)


def _run(views_dir: Path, optimize_dir: Path, maps_dir: Path, out: Path, model_dir: Path, head_dir: Path,
         settings: Settings) -> dict[str, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    timings: dict[str, float] = {}
    for d, what in ((views_dir, "views"), (optimize_dir, "optimize")):
        if not d.is_dir():
            raise InputError(d, f"{what} folder not found")
    # format checked by name only: schema-validating views.json's landmark arrays takes ~1.5 s
    vdoc = _read(views_dir / "views.json", "hifihead.views/1")
    odoc = _read(optimize_dir / "optimize.json", "hifihead.optimize/1")
    model = package.load(model_dir)
    face = artefacts.read_ply(optimize_dir / "mesh.ply")["vertices"].astype(np.float64)
    if len(face) != model.n_vertices:
        raise InputError(model_dir, f"model package has {model.n_vertices} vertices, optimize's mesh.ply {len(face)}: "
                                    "another topology")
    head_model = load_head_model(head_dir, model)
    maps = find_maps(maps_dir)
    view, used = _reference_view(views_dir, vdoc, odoc)
    image = artefacts.read_image(views_dir / view["color"])
    timings["read_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    done = complete.complete(model, head_model, face, settings.ridge, settings.back_weight)
    head = done.vertices
    timings["complete_s"] = time.perf_counter() - t

    t = time.perf_counter()
    eyes = {}
    for side in ("left", "right"):
        placed, eyes[side] = accessories.place_eye(model, head, side)
        head[np.asarray(model.vertex_sets[f"eyeball_{side}"])] = placed
    head, teeth = accessories.place_teeth(model, head)
    mouth = accessories.mouth_sets(model, teeth.jaw_weight)
    timings["accessories_s"] = time.perf_counter() - t

    t = time.perf_counter()
    m2c = np.asarray(used["model_to_camera"], np.float64).reshape(4, 4)
    depths = np.array([(m2c[:3, :3] @ eyes[s].centre + m2c[:3, 3])[2] for s in ("right", "left")])
    normal_cam = m2c[:3, :3] @ np.array([0.0, 0.0, 1.0])
    points = np.asarray((view.get("landmarks") or {}).get("points2d") or np.zeros((0, 2)), np.float64)
    notes = []
    if len(points) >= 478:
        iris_est = iris.estimate(image, points, float(view["color_intrinsics"]["fx"]), depths,
                                 np.asarray(used["sh"]), normal_cam / np.linalg.norm(normal_cam), views_dir)
    else:                                   # views from a detector without iris points
        iris_est = iris.Iris(colour_linear=np.asarray(iris.DEFAULT_COLOUR), radius_mm=iris.DEFAULT_RADIUS_MM, radius_px=[])
        notes.append(f"front view has {len(points)} landmarks, not MediaPipe's 478: default iris colour and size")
    # the iris's angular size on the mean eyeball the eye texture is painted on
    scale = float(np.cbrt(np.linalg.det(eyes["left"].transform[:3, :3])))
    inner = model.mean[model.vertex_sets["iris_left"]].astype(np.float64)
    inner_r = accessories.eyeball_sphere(inner)[1] * 1e3
    iris_deg = float(np.degrees(np.arcsin(np.clip(iris_est.radius_mm / scale / inner_r, 0.2, 0.8))))
    tiles = textures.make_tiles(model, head_model.templates, maps.albedo, maps.normal, iris_est.colour_linear, iris_deg)
    timings["textures_s"] = time.perf_counter() - t

    metrics = {
        "face_change_mm": float(np.abs(head - face)[model.regions["face_A"] > 0].max() * 1e3),
        "seam_angle_deg_max": complete.seam_angle_deg(model, head),
        "seam_angle_deg_max_fitted": complete.seam_angle_deg(model, face),
        "eye_penetration_mm": {k: max(eyes["left"].penetration_mm[k], eyes["right"].penetration_mm[k])
                               for k in ("neutral", "blink")},
        "teeth_outside_lips": teeth.outside,
        "teeth_setback_mm": teeth.setback_mm,
        "regression_rms_mm": done.fit_rms_mm,
        "texture_seam_max_8bit": tiles.seam_max_8bit,
    }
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
        for name, tile, parts, alpha, *maps in MATERIALS:
            a, n = f"textures/tile{tile}_albedo.png", f"textures/tile{tile}_normal.png"
            if maps:
                a, n = f"textures/{maps[0]}_albedo.png", f"textures/{maps[0]}_normal.png"
                img = own[maps[0]]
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
        artefacts.write_ply(tmp / "head.ply", head, model.triangles)
        doc = {
            "model": str(model_dir), "head_model": str(head_dir),
            "inputs": {"views": str(views_dir), "optimize": str(optimize_dir), "maps": str(maps_dir)},
            "identity": [float(c) for c in odoc["shape"]["identity"]],
            "head_coefficients": [float(c) for c in done.coefficients],
            "reference": {"group": odoc["reference"]["group"], "frame": int(odoc["reference"]["frame"]),
                          "camera": "upright", "model_to_camera": m2c.ravel().tolist()},
            "parts": {
                **{f"eyeball_{s}": {"centre": eyes[s].centre.tolist(), "radius_m": eyes[s].radius_m,
                                    "transform": eyes[s].transform.ravel().tolist()} for s in ("left", "right")},
                "teeth_upper": {"transform": teeth.upper.ravel().tolist(), "pivot": teeth.pivot.tolist(),
                                "moves_with": "skull", "vertices": mouth["upper"].tolist()},
                "teeth_lower": {"transform": teeth.lower.ravel().tolist(), "pivot": teeth.pivot.tolist(),
                                "moves_with": "jaw", "vertices": mouth["lower"].tolist()},
                "tongue": {"moves_with": "jaw", "vertices": mouth["tongue"].tolist()},
            },
            "jaw_pivot": teeth.pivot.tolist(),
            "iris": {"colour_linear": iris_est.colour_linear.tolist(), "radius_mm": iris_est.radius_mm,
                     "radius_px": iris_est.radius_px, "angular_radius_deg": iris_deg},
            "materials": materials,
            "settings": {"ridge": settings.ridge, "back_weight": settings.back_weight},
            "metrics": metrics,
            "notes": notes,
            "files": {"mesh": "head.ply", "textures": "textures/"},
        }
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        timings["total_cpu_s"] = time.process_time() - c0      # comparable on a loaded machine
        doc["timings"] = timings
        artefacts.write_json(tmp / "head.json", doc, FORMAT)
    return doc
