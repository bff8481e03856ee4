"""regional-fit: de-lit unwrap of the views -> regional bases fit at lo -> hi albedo + normal.

Output folder (written atomically; names per the shared contract, "_2048" / "_512" kept
whatever the bases' resolutions, the JSON says the real ones)::

    DIR/regional-fit.json      format hifihead.regional-fit/1
    DIR/albedo_2048.exr/.png   fitted albedo, tile 0, linear half EXR / sRGB PNG, hi resolution
    DIR/normal_2048.exr/.png   tangent-space unit normals (population convention), PNG (n + 1) / 2
    DIR/delit_512.exr/.png     the de-lit, unwrapped, blended albedo (lo), 0 where unseen
    DIR/weight_512.png         the fit's per-texel weight (0..255)
    DIR/coefficients.npz       per-region coefficients (one std units), keyed by region
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np

from .. import artefacts
from ..color import srgb_encode_8bit
from ..errors import InputError
from ..model import package
from . import bases as tb
from . import delight, detail, regional

FORMAT = "hifihead.regional-fit/1"
VIEWS_FORMAT = "hifihead.views/1"
OPTIMIZE_FORMAT = "hifihead.optimize/1"
NORMAL_CONVENTION = ("tangent space: x = +u tangent, y = +v bitangent (up the image, OpenGL / MikkTSpace 'Y+'), "
                     "z = surface normal; EXR unit vectors, PNG (n + 1) / 2")


def normal_png(normal: np.ndarray) -> np.ndarray:
    return np.round(np.clip((normal + 1.0) * 0.5, 0, 1) * 255).astype(np.uint8)


def check_bases(bases: tb.RegionalBases, model: package.MorphableModel, root: Path, hi: int | None) -> None:
    """Bases built for another topology, UV layout or output resolution are input errors."""
    n = bases.manifest.get("model", {}).get("n_vertices")
    if n != model.n_vertices:
        raise InputError(root, f"bases built for a model of {n} vertices, the model has {model.n_vertices}")
    if hi is not None and bases.hi != hi:
        raise InputError(root, f"bases at {bases.hi} px, {hi} px requested")


@contextlib.contextmanager
def single_threaded():
    """One BLAS thread: every array here is small or tall and skinny, and on a loaded 2-core
    machine worker threads only spin (measured: the de-lit unwrap 22.9 s wall / 3.0 s CPU with
    the default threads, 8.6 s / 1.0 s with one). The stage imports no torch."""
    from ..parallel import one_blas_thread

    with one_blas_thread():
        yield


def run(views_dir: Path, optimize_dir: Path, out: Path, bases_dir: Path, model_dir: Path,
        hi: int | None = None, w_tv: float = regional.W_TV, ridge: float = regional.RIDGE,
        min_cos: float = delight.MIN_COS, shadow: float = delight.SHADOW, seam_sigma: float = 0.0,
        low_sigma: float = delight.LOW_SIGMA, feather: float = regional.FEATHER_SIGMA,
        global_lips: float = regional.GLOBAL_SHARE["lips"], capture_detail: float = 1.0, fine_band: float = 1.0,
        normal_sigma: float = detail.NORMAL_SIGMA) -> dict:
    """Run regional-fit; writes OUT atomically and returns the regional-fit.json document.
    seam_sigma > 0 adds ``regional.residual_correction`` with that sigma (lo texels);
    global_lips is the lips' share of optimize's global albedo (``regional.blend_global``);
    capture_detail scales the gains of the de-lit unwrap's band (``detail.transfer``, 0 = off),
    fine_band the fit's finer detail kept there; normal_sigma smooths the normal map
    (``detail.smooth_normals``, 0 = the bases' synthesis as it is)."""
    with single_threaded():
        return _run(views_dir, optimize_dir, out, bases_dir, model_dir, hi, w_tv, ridge, min_cos, shadow, seam_sigma,
                    low_sigma, feather, global_lips, capture_detail, fine_band, normal_sigma)


def global_albedo(optimize_dir: Path, opt: dict, resolution: int) -> np.ndarray:
    """optimize's global albedo (tile 0) area-resampled to (R, R, 3) float32 linear RGB."""
    return resampled(read_global_albedo(optimize_dir, opt), resolution)


def read_global_albedo(optimize_dir: Path, opt: dict) -> np.ndarray:
    """optimize's global albedo as stored, (H, W, >= 3)."""
    path = optimize_dir / opt.get("files", {}).get("albedo", "albedo.exr")
    if not path.is_file():
        raise InputError(path, "optimize's global albedo is missing (regional-fit takes its low band from it)")
    img = artefacts.read_exr(path)
    if img.ndim != 3 or img.shape[2] < 3:
        raise InputError(path, f"albedo of shape {img.shape}, expected (H, W, 3)")
    return img


def resampled(img: np.ndarray, resolution: int) -> np.ndarray:
    """(H, W, >= 3) -> (R, R, 3) float32: area average when shrinking, bilinear when growing."""
    import cv2

    interp = cv2.INTER_AREA if img.shape[0] > resolution else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(img[..., :3], np.float32), (resolution, resolution), interpolation=interp)


def _run(views_dir: Path, optimize_dir: Path, out: Path, bases_dir: Path, model_dir: Path, hi: int | None,
         w_tv: float, ridge: float, min_cos: float, shadow: float, seam_sigma: float, low_sigma: float,
         feather: float, global_lips: float, capture_detail: float, fine_band: float, normal_sigma: float) -> dict:
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    opt = artefacts.read_json(optimize_dir / "optimize.json", OPTIMIZE_FORMAT)
    views_doc = artefacts.read_json(views_dir / "views.json", VIEWS_FORMAT)
    model = package.load(model_dir)
    bases = tb.load(bases_dir)
    check_bases(bases, model, bases_dir, hi)
    mesh = artefacts.read_ply(optimize_dir / opt["files"]["mesh"])
    V = np.asarray(mesh["vertices"], np.float64)
    if V.shape != model.mean.shape:
        raise InputError(optimize_dir / opt["files"]["mesh"], f"{len(V)} vertices, the model has {model.n_vertices}")
    timings["load_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    stored = read_global_albedo(optimize_dir, opt) if low_sigma > 0 or global_lips > 0 else None
    # the capture's detail band is unwrapped at its own resolution in the same pass (bases whose
    # low resolution is the detail's, real captures' default 512, need only the one map)
    resolutions = [bases.lo]
    if capture_detail > 0 and bases.lo != detail.RESOLUTION:
        resolutions.append(detail.RESOLUTION)
    texs = delight.delit_unwraps(views_dir, views_doc, opt, model, V, resolutions, min_cos=min_cos, shadow=shadow,
                                 references=[resampled(stored, r) if low_sigma > 0 else None for r in resolutions],
                                 low_sigma=low_sigma)
    tex, fine = texs[0], texs[-1]
    if not tex.covered.any():
        raise InputError(views_dir, "no face texel is visible in any view")
    inside = bases.labels_lo != 255
    if (tex.covered & ~inside).sum() > 0.01 * inside.sum():
        raise InputError(bases_dir, "the bases' face charts do not match the model's UV layout")
    timings["delight_s"] = time.perf_counter() - t

    t = time.perf_counter()
    coeffs = regional.fit_coefficients(bases, tex.albedo, tex.weight, w_tv=w_tv, ridge=ridge)
    timings["fit_s"] = time.perf_counter() - t
    t = time.perf_counter()
    albedo, normal = regional.synthesize(bases, coeffs, feather=feather)
    if seam_sigma > 0:
        albedo = albedo + regional.residual_correction(bases, coeffs, tex.albedo, tex.weight, sigma=seam_sigma)
    if global_lips > 0:
        albedo = regional.blend_global(bases, albedo, resampled(stored, bases.hi), {"lips": global_lips})
    normal = detail.smooth_normals(normal, normal_sigma)
    timings["synthesize_s"] = time.perf_counter() - t
    if capture_detail > 0:
        t = time.perf_counter()
        albedo = detail.transfer(albedo, fine.albedo, fine.covered, bases.labels_hi, bases.regions,
                                 share=capture_detail, fine=fine_band)
        timings["detail_s"] = time.perf_counter() - t

    t = time.perf_counter()
    files = {"albedo": "albedo_2048.exr", "albedo_preview": "albedo_2048.png", "normal": "normal_2048.exr",
             "normal_preview": "normal_2048.png", "delit": "delit_512.exr", "delit_preview": "delit_512.png",
             "weight": "weight_512.png", "coefficients": "coefficients.npz"}
    with artefacts.atomic_dir(out) as tmp:
        artefacts.write_exr(tmp / files["albedo"], albedo, half=True)
        artefacts.write_image(tmp / files["albedo_preview"], srgb_encode_8bit(albedo))
        artefacts.write_exr(tmp / files["normal"], normal, half=True)
        artefacts.write_image(tmp / files["normal_preview"], normal_png(normal))
        artefacts.write_exr(tmp / files["delit"], tex.albedo)
        artefacts.write_image(tmp / files["delit_preview"], srgb_encode_8bit(tex.albedo))
        artefacts.write_image(tmp / files["weight"], np.round(np.clip(tex.weight, 0, 1) * 255).astype(np.uint8))
        np.savez(tmp / files["coefficients"], **coeffs)
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        doc = {
            "inputs": {"views": str(views_dir), "optimize": str(optimize_dir), "bases": str(bases_dir),
                       "model": str(model_dir)},
            "resolution": {"lo": bases.lo, "hi": bases.hi},
            "uv_tile": 0,
            "color": "linear sRGB primaries, diffuse albedo (EXR half float); PNG sRGB-encoded",
            "normal": NORMAL_CONVENTION,
            "files": files,
            "regions": {name: {"n_coefficients": int(len(c)), "texels_lo": int(len(bases.index_lo[k])),
                               "coverage": float(tex.covered.ravel()[bases.index_lo[k]].mean())
                               if len(bases.index_lo[k]) else 0.0}
                        for k, (name, c) in enumerate(coeffs.items())},
            "settings": {"w_tv": w_tv, "ridge": ridge, "min_cos": min_cos, "shadow": shadow, "seam_sigma": seam_sigma,
                         "low_sigma": low_sigma, "feather": feather, "global_lips": global_lips,
                         "capture_detail": capture_detail, "fine_band": fine_band, "normal_sigma": normal_sigma,
                         "detail_resolution": detail.RESOLUTION},
            "coverage": float(tex.covered[inside].mean()),
            "views": tex.views,
            "timings": timings,
        }
        artefacts.write_json(tmp / "regional-fit.json", doc, FORMAT)
    return doc
