"""A synthetic head population on disk: one folder per subject, an index written last.

Layout (schemas ``data_schema/head-dataset.v1.schema.json`` and ``head-params.v1``)::

    DATASET/dataset.json              the index; written once every subject 0..n-1 is there
    DATASET/subjects/0000/mesh.ply    metres, model coordinates and topology, triangles,
                                      per-vertex sRGB color (uint8)
                          albedo.exr  face UV tile 0, linear RGB, half float
                          normal.exr  tangent-space unit normals, half float
                          albedo.png  512 px preview, sRGB-encoded
                          normal.png  512 px preview, (n + 1) / 2
                          params.json everything that generated the subject

Subject i depends only on (seed, i): ``np.random.default_rng([seed, i])`` is split into three
streams (shape, parameters, texture noise), so the shape and the parameters do not depend on
the map resolution either. Subjects are generated and written one at a time (never all in
memory), each folder atomically: a rerun skips the folders that exist and match, so an
interrupted run resumes, and shards (``first``/``count``) can run in parallel into the same
folder; whichever finishes the last subject writes dataset.json.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model import package
from ..model.package import MorphableModel
from . import heads, parts, skin
from .face_uv import FaceUV, build_face_uv
from ..color import srgb_encode, srgb_encode_8bit

DATASET_FORMAT = "hifihead.head-dataset/1"
PARAMS_FORMAT = "hifihead.head-params/1"
GENERATOR = {"name": "hifihead synth heads", "version": 1}
PREVIEW_PX = 512
MIN_RESOLUTION = 64


@dataclass
class Subject:
    """One generated head, everything in memory until it is written."""

    index: int
    shape: heads.HeadShape
    skin: skin.SkinParams
    eye: parts.EyeParams
    part_colors: dict[str, tuple[float, float, float]]
    maps: skin.SkinMaps
    vertex_colors: np.ndarray          # (N, 3) linear RGB


def subject_streams(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent (shape, parameters, texture) generators of subject ``index``."""
    shape_rng, params_rng, texture_rng = np.random.default_rng([seed, index]).spawn(3)
    return shape_rng, params_rng, texture_rng


def make_subject(model: MorphableModel, space: FaceUV, seed: int, index: int) -> Subject:
    """Generate subject ``index`` of the population ``seed`` (shape, parameters, maps)."""
    shape_rng, params_rng, texture_rng = subject_streams(seed, index)
    shape = heads.make_head(model, shape_rng)
    skin_params = skin.draw_skin_params(params_rng)
    eye = parts.draw_eye_params(params_rng, skin_params.melanin)
    part_colors = parts.draw_part_colors(params_rng, skin_params)
    maps = skin.skin_maps(space, skin_params, texture_rng)
    colors = parts.vertex_colors(model, space, maps.albedo, skin_params, part_colors, eye)
    return Subject(index, shape, skin_params, eye, part_colors, maps, colors)


def subject_dir(out: Path, index: int) -> Path:
    return out / "subjects" / f"{index:04d}"


def _identity(model_dir: Path, model: MorphableModel, seed: int, resolution: int) -> dict[str, Any]:
    """What makes a subject folder reusable by another run (n is not part of it: subject i
    is the same in a population of any size)."""
    return {"generator": GENERATOR, "model_name": model.manifest.get("name", model_dir.name),
            "n_vertices": model.n_vertices, "seed": seed, "resolution": resolution}


def params_document(model_dir: Path, model: MorphableModel, seed: int, resolution: int,
                    subject: Subject) -> dict[str, Any]:
    """The subject's params.json content."""
    s = subject.shape
    detail = {
        "direction": "along the identity shape's vertex normals averaged over "
                     f"{heads.DetailSpec().normal_smoothing_mm:g} mm",
        "regions": {r: {**s.stats["regions"][r],
                        "bumps": [{"vertex": b["vertex"], "sigma_mm": b["sigma_mm"],
                                   "amplitude_mm": b["amplitude_m"] * 1e3} for b in s.bumps[r]]}
                    for r in heads.DETAIL_REGIONS},
        "rms_mm": s.stats["detail"]["rms_mm"], "max_mm": s.stats["detail"]["max_mm"],
        "outside_face_max_mm": s.stats["outside_face_max_mm"],
        "unrepresentable": s.stats["unrepresentable"],
    }
    return {
        "population": _identity(model_dir, model, seed, resolution),
        "index": subject.index,
        "rng": "numpy.random.default_rng([seed, index]).spawn(3) -> shape, parameters, texture",
        "shape": {"identity": [float(c) for c in s.identity], "expression": "neutral", "detail": detail},
        "skin": skin.params_json(subject.skin),
        "eyes": asdict(subject.eye),
        "part_colors": {k: list(v) for k, v in subject.part_colors.items()},
        "flags": {"freckles": subject.skin.freckles > 0, "stubble": subject.skin.stubble is not None,
                  "moles": subject.skin.moles},
        "files": {"mesh": "mesh.ply", "albedo": "albedo.exr", "normal": "normal.exr",
                  "albedo_preview": "albedo.png", "normal_preview": "normal.png"},
    }


def _preview(img: np.ndarray) -> np.ndarray:
    """(R, R, 3) float in [0, 1] -> (P, P, 3) uint8, area-averaged down to PREVIEW_PX."""
    if img.shape[0] > PREVIEW_PX:
        img = cv2.resize(img, (PREVIEW_PX, PREVIEW_PX), interpolation=cv2.INTER_AREA)
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def write_subject(folder: Path, model: MorphableModel, subject: Subject, params: dict[str, Any]) -> None:
    """Write one subject folder atomically (all files or none)."""
    with artefacts.atomic_dir(folder) as tmp:
        colors = srgb_encode_8bit(subject.vertex_colors)
        artefacts.write_ply(tmp / "mesh.ply", subject.shape.vertices, model.triangles, colors=colors)
        artefacts.write_exr(tmp / "albedo.exr", subject.maps.albedo, half=True)
        artefacts.write_exr(tmp / "normal.exr", subject.maps.normal, half=True)
        artefacts.write_image(tmp / "albedo.png", _preview(srgb_encode(subject.maps.albedo)))
        artefacts.write_image(tmp / "normal.png", _preview((subject.maps.normal + 1) * 0.5))
        artefacts.write_json(tmp / "params.json", params, PARAMS_FORMAT)


def _existing(folder: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The params of a finished subject folder of this population, None if there is none;
    InputError if the folder belongs to another population."""
    path = folder / "params.json"
    if not path.exists():
        return None
    # written atomically after validation: check what identifies it, skip the (slow) schema
    params = artefacts.read_json(path)
    if not isinstance(params, dict) or params.get("format") != PARAMS_FORMAT or "population" not in params:
        raise InputError(path, f"not a {PARAMS_FORMAT} file: choose another --out")
    if params["population"] != identity:
        raise InputError(folder, f"belongs to another population ({params['population']}); "
                                 f"this run is {identity}: choose another --out")
    return params


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test."):
            pass
    except OSError as e:
        raise InputError(out, f"cannot write here ({e.strerror or e})") from None


def dataset_document(model_dir: Path, out: Path, model: MorphableModel, seed: int, n: int, resolution: int,
                     subjects: list[dict[str, Any]]) -> dict[str, Any]:
    """The dataset.json content for a complete population."""
    return {
        "generator": GENERATOR,
        "model": {"path": str(model_dir), "path_from_dataset": _relative(model_dir, out),
                  "name": model.manifest.get("name", model_dir.name),
                  "source_sha256": model.manifest.get("source", {}).get("sha256", "")},
        "topology": {"n_vertices": model.n_vertices, "n_triangles": len(model.triangles),
                     "uv": "the model package's topology.npz (uv, triangle_uv): UDIM, tile = floor(u)",
                     "face_map_tile": 0,
                     "face_map_triangles": "part 'face' triangles whose UV centroid has u < 1"},
        "seed": seed, "n": n, "resolution": resolution,
        "units": "m",
        "maps": {
            "albedo": {"encoding": "linear sRGB primaries, half-float EXR (R, G, B), de-lit diffuse albedo",
                       "preview": f"albedo.png, sRGB-encoded, {PREVIEW_PX} px"},
            "normal": {"space": "tangent",
                       "convention": "x = +u tangent, y = +v bitangent (up the image, OpenGL / MikkTSpace 'Y+'), "
                                     "z = surface normal; world normal = normalize(x T + y B + z N)",
                       "encoding": "unit vectors, half-float EXR (R, G, B) = (x, y, z)",
                       "preview": f"normal.png, (n + 1) / 2, {PREVIEW_PX} px"},
            "texel_convention": "row 0 = v 1 (top); texel (r, c) centre at u = tile + (c + 0.5) / R, "
                                "v = 1 - (r + 0.5) / R",
            "padding": "texels off the UV charts hold the nearest chart texel",
        },
        "mesh": {"vertex_colors": "sRGB-encoded uint8; face tile: the albedo map blurred to the mesh's "
                                   "vertex spacing; other parts: params.json part_colors; eyeballs: iris pattern"},
        "subjects": subjects,
    }


def _subject_entry(index: int, params: dict[str, Any]) -> dict[str, Any]:
    rel = f"subjects/{index:04d}"
    return {"index": index, "path": rel, "mesh": f"{rel}/mesh.ply", "albedo": f"{rel}/albedo.exr",
            "normal": f"{rel}/normal.exr", "params": f"{rel}/params.json",
            "melanin": params["skin"]["melanin"], "iris": params["eyes"]["iris_name"],
            "freckles": params["flags"]["freckles"], "stubble": params["flags"]["stubble"]}


@dataclass
class RunSummary:
    written: int
    skipped: int
    missing: int           # subjects of 0..n-1 still absent after this run (-1: not checked)
    dataset_json: Path | None


def generate(model_dir: Path, out: Path, n: int, seed: int = 0, resolution: int = 2048,
             first: int = 0, count: int | None = None,
             progress: Callable[[Iterable[int], str, int], Iterator[int]] | None = None,
             index: bool = True) -> RunSummary:
    """Generate subjects first .. first + count - 1 (default: all n) of the population into
    ``out``, skipping finished ones, and write dataset.json when all n are there (unless
    ``index`` is false: a workflow's shard jobs leave the index to one job of its own, so
    no job's output appears as a side effect of another)."""
    model_dir, out = Path(model_dir), Path(out)
    if n < 1:
        raise InputError(None, f"the population size n must be at least 1 (got {n})")
    if resolution < MIN_RESOLUTION:
        raise InputError(None, f"the map resolution must be at least {MIN_RESOLUTION} texels (got {resolution})")
    count = n - first if count is None else count
    if first < 0 or count < 1 or first + count > n:
        raise InputError(None, f"subjects first={first} count={count} are not a range inside 0..{n - 1}")
    if not (model_dir / "model.json").exists():
        raise InputError(model_dir, "not a model package (no model.json): run 'hifihead model import-ict' first")
    model = package.load(model_dir)
    _check_writable(out)
    identity = _identity(model_dir, model, seed, resolution)

    index_path = out / "dataset.json"
    if index_path.exists():
        old = artefacts.read_json(index_path, DATASET_FORMAT)
        if (old["seed"], old["resolution"]) != (seed, resolution):
            raise InputError(index_path, f"holds a population with seed {old['seed']} at resolution "
                                         f"{old['resolution']}: choose another --out")

    space: FaceUV | None = None
    written = skipped = 0
    indices: Iterable[int] = range(first, first + count)
    if progress is not None:
        indices = progress(indices, "synth heads", count)
    for i in indices:
        folder = subject_dir(out, i)
        if _existing(folder, identity) is not None:
            skipped += 1
            continue
        if space is None:
            space = build_face_uv(model, resolution)          # once, and only if needed
        subject = make_subject(model, space, seed, i)
        write_subject(folder, model, subject, params_document(model_dir, model, seed, resolution, subject))
        written += 1
        del subject

    if not index:
        return RunSummary(written, skipped, -1, None)
    entries, missing = [], 0
    for i in range(n):
        params = _existing(subject_dir(out, i), identity)
        if params is None:
            missing += 1
        else:
            entries.append(_subject_entry(i, params))
    if missing:
        return RunSummary(written, skipped, missing, None)
    artefacts.write_json(index_path, dataset_document(model_dir, out, model, seed, n, resolution, entries), DATASET_FORMAT)
    return RunSummary(written, skipped, 0, index_path)


def _relative(model_dir: Path, out: Path) -> str:
    """The model folder relative to the dataset folder (so a moved pair still finds it)."""
    try:
        return os.path.relpath(model_dir.resolve(), out.resolve())
    except ValueError:
        return str(model_dir)
