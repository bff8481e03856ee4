"""complete-head: the fitted face of optimize -> a full head with eyes and teeth placed and
the iris measured (``head.json``, ``head.ply``; format in ``data_schema/head.v2.schema.json``).
Its textures are head-textures' (``head/texturing.py``): the geometry does not wait for the
face maps, so the rig and the hair run beside regional-fit and refine-maps."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model import package
from ..parallel import one_blas_thread
from . import HEAD_FORMAT, accessories, complete, iris
from .model import load as load_head_model

FORMAT = HEAD_FORMAT


@dataclass
class Settings:
    """ridge: head-model regression prior (1 = a 1 mm residual weighs one std of a mode);
    back_weight: weight of the reference back head on B relative to the face on D."""

    ridge: float = 3.0
    back_weight: float = 0.0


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


def run(views_dir: Path, optimize_dir: Path, out: Path, model_dir: Path, head_dir: Path,
        settings: Settings = Settings()) -> dict[str, Any]:
    """Complete the head and write OUT; returns head.json's document."""
    with one_blas_thread():         # (N, 3) vertex and texel products: OpenBLAS threads only spin
        return _run(views_dir, optimize_dir, out, model_dir, head_dir, settings)


def _run(views_dir: Path, optimize_dir: Path, out: Path, model_dir: Path, head_dir: Path,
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
    head_model = load_head_model(head_dir, model, templates=False)     # the tiles are head-textures'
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
    timings["iris_s"] = time.perf_counter() - t

    metrics = {
        "face_change_mm": float(np.abs(head - face)[model.regions["face_A"] > 0].max() * 1e3),
        "seam_angle_deg_max": complete.seam_angle_deg(model, head),
        "seam_angle_deg_max_fitted": complete.seam_angle_deg(model, face),
        "eye_penetration_mm": {k: max(eyes["left"].penetration_mm[k], eyes["right"].penetration_mm[k])
                               for k in ("neutral", "blink")},
        "teeth_outside_lips": teeth.outside,
        "teeth_setback_mm": teeth.setback_mm,
        "regression_rms_mm": done.fit_rms_mm,
    }
    t = time.perf_counter()
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "head.ply", head, model.triangles)
        doc = {
            "model": str(model_dir), "head_model": str(head_dir),
            "inputs": {"views": str(views_dir), "optimize": str(optimize_dir)},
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
            "settings": {"ridge": settings.ridge, "back_weight": settings.back_weight},
            "metrics": metrics,
            "notes": notes,
            "files": {"mesh": "head.ply"},
        }
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        timings["total_cpu_s"] = time.process_time() - c0      # comparable on a loaded machine
        doc["timings"] = timings
        artefacts.write_json(tmp / "head.json", doc, FORMAT)
    return doc
