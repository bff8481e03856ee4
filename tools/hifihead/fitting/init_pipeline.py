"""The fit-init stage end to end: views.json -> shape + poses -> blended texture -> albedo.

See ``stages/fit_init.py`` for the output folder layout.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .. import artefacts
from ..capture.camera import Intrinsics
from ..color import srgb_decode_8bit, srgb_encode_8bit
from ..errors import InputError
from ..geometry import vertex_normals
from ..model import package
from ..parallel import one_blas_thread as _one_blas_thread   # small K x 3L matrices
from ..parallel import process_pool
from ..render.uv import nearest_inside_approx
from . import landmarks as L
from . import shape_init, texture_init

FORMAT = "hifihead.fit-init/1"
VIEWS_FORMAT = "hifihead.views/1"
FRONT_CONTOUR = np.arange(4, 13)    # a frontal outline is the jaw only around the chin


def _matrix(m: list) -> np.ndarray:
    return np.asarray(m, np.float64).reshape(4, 4)


def view_landmarks(views: list[dict], model: package.MorphableModel) -> list[shape_init.ViewLandmarks]:
    lm68 = np.asarray(model.vertex_sets["landmarks68"])
    out = []
    for v in views:
        fixed, contour = L.view_correspondences(v, lm68, model.triangles)
        use = FRONT_CONTOUR if v["group"] == "front" else np.arange(17)
        out.append(shape_init.ViewLandmarks(v["group"], fixed, contour, use))
    return out


def unwrap(views_dir: Path, view: dict, pose: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
           layout: texture_init.TexelLayout, texels_model: tuple[np.ndarray, np.ndarray]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One view's partial texture: colour (R, R, 3), cos weight (R, R) and the landmark hull
    at its texels (R, R) bool. vertices (N, 3) the fitted shape (model coordinates), pose the
    4x4 model -> camera, texels_model the layout's (points, normals) baked on that shape."""
    K = Intrinsics.from_json(view["color_intrinsics"])
    img = artefacts.read_image(views_dir / view["color"])
    if img.ndim != 3 or img.shape[0] != K.height or img.shape[1] != K.width:
        raise InputError(views_dir / view["color"], f"image shape {img.shape} does not match its intrinsics")
    lin = srgb_decode_8bit(img[..., :3])
    R, t = pose[:3, :3], pose[:3, 3]
    P, N = texels_model
    col, w, pix = texture_init.unwrap_view(vertices @ R.T + t, None, triangles, layout, lin, K,
                                           texels=(P @ R.T + t, N @ R.T))
    pts2d = np.array([[np.nan, np.nan] if p is None else p for p in view["landmarks"]["points2d"]], np.float64)
    return col, w, texture_init.sample_mask(texture_init.hull_mask(pts2d, K), pix)


_SHARED: dict = {}      # unwrap's common arguments, inherited by a forked worker (not pickled)


def _share(*common) -> None:
    _SHARED["common"] = common


def _unwrap_shared(jobs: list[tuple[dict, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    views_dir, vertices, triangles, layout, texels = _SHARED["common"]
    return [unwrap(views_dir, v, T, vertices, triangles, layout, texels) for v, T in jobs]


def unwrap_views(views_dir: Path, views: list[dict], poses: list[np.ndarray], vertices: np.ndarray,
                 triangles: np.ndarray, layout: texture_init.TexelLayout,
                 texels_model: tuple[np.ndarray, np.ndarray], workers: int = 1) -> list[tuple]:
    """``unwrap`` of every view, in order. With ``workers`` 2 the second half of the views is
    unwrapped in a second process while this one does the first: the unwraps are numpy and
    OpenCV calls on arrays of ~0.3 M texels that hold the GIL between them, so two threads do
    not run them faster (measured), two processes do."""
    jobs = list(zip(views, poses))
    if workers < 2 or len(jobs) < 2:
        return [unwrap(views_dir, v, T, vertices, triangles, layout, texels_model) for v, T in jobs]
    half = (len(jobs) + 1) // 2
    with process_pool(1, _share, (views_dir, vertices, triangles, layout, texels_model)) as pool:
        rest = pool.submit(_unwrap_shared, jobs[half:])
        first = [unwrap(views_dir, v, T, vertices, triangles, layout, texels_model) for v, T in jobs[:half]]
        return first + rest.result()


def run(views_dir: Path, out: Path, model_dir: Path, albedo_dir: Path | None = None,
        resolution: int = 512, n_components: int | None = None, shape_reg: float = 1.0,
        albedo_reg: float = 1.0, iterations: int = 8, levels: int = 5, workers: int = 1) -> dict:
    """Run fit-init; writes OUT atomically and returns the fit-init.json document. ``workers``:
    processes that unwrap the views (``unwrap_views``)."""
    with _one_blas_thread():
        return _run(views_dir, out, model_dir, albedo_dir, resolution, n_components, shape_reg,
                    albedo_reg, iterations, levels, workers)


def _run(views_dir: Path, out: Path, model_dir: Path, albedo_dir: Path | None, resolution: int,
         n_components: int | None, shape_reg: float, albedo_reg: float, iterations: int,
         levels: int, workers: int) -> dict:
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    doc = artefacts.read_json(views_dir / "views.json", VIEWS_FORMAT)
    views = doc["views"]
    model = package.load(model_dir)
    alb = None
    if albedo_dir is not None:
        from ..albedo import model as albedo_model
        alb = albedo_model.load(albedo_dir)
        resolution = alb.resolution
    names = [v["group"] for v in views]
    front = names.index("front") if "front" in names else 0

    timings["load_s"] = time.perf_counter() - t0

    t_shape = time.perf_counter()
    obs = view_landmarks(views, model)
    for o in obs:
        if len(o.fixed) < 6:
            raise InputError(views_dir / "views.json", f"view {o.name}: only {len(o.fixed)} landmarks with depth")
    fit = shape_init.fit_shape(model.mean, model.identity, model.vertex_sets, obs, n_components=n_components,
                               reg=shape_reg, iterations=iterations)
    V = model.shape(fit.coeffs)
    Nrm = vertex_normals(V, model.triangles)
    timings["shape_s"] = time.perf_counter() - t_shape

    t1 = time.perf_counter()
    layout = texture_init.texel_layout(model.uv, model.triangle_uv, model.face_triangles(), resolution)
    texels = texture_init.bake_texels(layout, V, Nrm, model.triangles)   # once, moved per view
    unwrapped = unwrap_views(views_dir, views, fit.poses, V, model.triangles, layout, texels, workers)
    colours, weights, hulls = (list(x) for x in zip(*unwrapped))
    masks = texture_init.view_masks(weights, hulls, front=front)
    blend, covered = texture_init.pyramid_blend(colours, masks, levels=levels)
    blend = np.clip(blend, 0.0, 1.0)
    timings["texture_s"] = time.perf_counter() - t1

    coeffs_alb = None
    if alb is not None:
        t2 = time.perf_counter()
        valid = covered & layout.mask
        coeffs_alb = texture_init.fit_albedo(blend, valid, alb.mean, alb.basis, reg=albedo_reg,
                                             stride=max(1, resolution // 256))
        fitted = alb.albedo(coeffs_alb)
        filled = np.where(covered[..., None], blend, fitted)        # unseen texels from the model
        timings["albedo_s"] = time.perf_counter() - t2
    else:
        rows, cols = nearest_inside_approx(covered) if covered.any() else (None, None)
        filled = blend if rows is None else np.where(covered[..., None], blend, blend[rows, cols])

    front_T = fit.poses[front]
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_ply(tmp / "mesh.ply", V, model.triangles)
        artefacts.write_ply(tmp / "mesh_front.ply", V @ front_T[:3, :3].T + front_T[:3, 3], model.triangles)
        artefacts.write_json(tmp / "mesh_front.json", {"reference_frame": int(views[front]["frame"]),
                                                       "camera": "upright"})
        artefacts.write_exr(tmp / "texture.exr", filled)
        artefacts.write_image(tmp / "texture.png", srgb_encode_8bit(filled))
        artefacts.write_image(tmp / "coverage.png", (covered * 255).astype(np.uint8))
        (tmp / "masks").mkdir()
        (tmp / "partial").mkdir()
        for name, m, col, w in zip(names, masks, colours, weights):
            artefacts.write_image(tmp / "masks" / f"{name}.png", (m * 255).astype(np.uint8))
            artefacts.write_image(tmp / "partial" / f"{name}.png", srgb_encode_8bit(col * (w > 0)[..., None]))
        if alb is not None:
            artefacts.write_exr(tmp / "albedo_init.exr", fitted)
            artefacts.write_image(tmp / "albedo_init.png", srgb_encode_8bit(fitted))
        timings["total_s"] = time.perf_counter() - t0
        result = {
            "views": str(views_dir), "model": str(model_dir),
            "albedo_model": None if albedo_dir is None else str(albedo_dir),
            "shape": {"basis": model.manifest.get("name", ""), "n_components": int(len(fit.coeffs)), "identity": fit.coeffs, "reg": shape_reg,
                      "iterations": iterations, "cost": fit.history},
            "albedo": None if coeffs_alb is None else {"n_components": int(len(coeffs_alb)), "coefficients": coeffs_alb,
                                                       "reg": albedo_reg},
            "front": names[front],
            "poses": [{"group": n, "frame": int(v["frame"]), "model_to_camera": T.reshape(-1),
                       "rms_mm": rms, "landmarks_used": int(len(o.fixed)), "contour_matched": cm,
                       "mask_texels": int(m.sum())}
                      for n, v, T, rms, o, cm, m in zip(names, views, fit.poses, fit.rms_mm, obs,
                                                        fit.contour_matched, masks)],
            "texture": {"resolution": resolution, "uv_tile": 0, "levels": levels, "color": "linear RGB",
                        "coverage": float(covered.sum() / max(layout.mask.sum(), 1))},
            "files": {"mesh": "mesh.ply", "mesh_front": "mesh_front.ply", "texture": "texture.exr",
                      "texture_preview": "texture.png", "coverage": "coverage.png",
                      "masks": {n: f"masks/{n}.png" for n in names},
                      "partial": {n: f"partial/{n}.png" for n in names},
                      "albedo": None if alb is None else "albedo_init.exr"},
            "timings": timings,
        }
        artefacts.write_json(tmp / "fit-init.json", result, FORMAT)
    return artefacts.read_json(out / "fit-init.json")

