"""Reading a rig folder (``hifihead rig``) with its textures folder (``hifihead
head-textures``) and an optional hair folder (``hifihead hair``) for export, with every check
done before anything is written."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..model import package
from ..schemas import schema_path, validate_format

RIG_FORMAT = "hifihead.rig/2"
TEXTURES_FORMAT = "hifihead.head-textures/1"
HAIR_FORMAT = "hifihead.hair/1"
ALPHA_MODES = ("OPAQUE", "MASK", "BLEND")


@dataclass
class Material:
    """One material of the head: the parts it covers in one UDIM tile, its maps (absolute
    paths; normal may be None) and how alpha is used."""

    name: str
    parts: list[str]
    tile: int
    albedo: Path
    normal: Path | None
    alpha: str


@dataclass
class Rig:
    """A loaded rig: the neutral head and its morph targets, on the model's topology, with
    the materials of its textures folder."""

    root: Path
    textures: Path               # the head-textures folder the materials' maps are in
    doc: dict[str, Any]
    neutral: np.ndarray          # (N, 3) float32, model coordinates, metres
    targets: np.ndarray          # (K, N, 3) float32 offsets from neutral at weight 1
    target_names: list[str]      # K names (ARKit order)
    model: package.MorphableModel
    materials: list[Material]


@dataclass
class Hair:
    """A rigid hair mesh (no morph targets) and its RGBA albedo."""

    root: Path
    vertices: np.ndarray    # (H, 3) float32 model coordinates
    normals: np.ndarray     # (H, 3) float32 unit
    uv: np.ndarray          # (H, 2) float32, v up (render/uv.py)
    triangles: np.ndarray   # (T, 3) int32
    albedo: Path


def _read_doc(path: Path, format_name: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """A JSON artefact checked against its schema when the schema is present (rig and hair
    are other stages' formats), and for the keys export reads in any case."""
    doc = artefacts.read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != format_name:
        raise InputError(path, f"expected a JSON object of format {format_name!r}")
    if schema_path(format_name).is_file():
        validate_format(doc, format_name, path)
    missing = [k for k in keys if k not in doc]
    if missing:
        raise InputError(path, f"missing {missing}")
    return doc


def _materials(doc_path: Path, docs: list[dict[str, Any]], part_names: list[str]) -> list[Material]:
    """The materials listed in ``doc_path`` (maps relative to its folder), checked."""
    root = doc_path.parent
    out = []
    for m in docs:
        if not isinstance(m, dict) or not {"name", "parts", "tile", "albedo"} <= set(m):
            raise InputError(doc_path, "each material needs name, parts, tile and albedo")
        unknown = sorted(set(m["parts"]) - set(part_names))
        if unknown:
            raise InputError(doc_path, f"material {m['name']!r} names unknown parts {unknown}")
        maps = {}
        for key in ("albedo", "normal"):
            if m.get(key) is None:
                maps[key] = None
                continue
            path = root / m[key]
            if not path.is_file():
                raise InputError(path, f"texture of material {m['name']!r} not found")
            with open(path, "rb") as f:
                if f.read(8) != b"\x89PNG\r\n\x1a\n":
                    raise InputError(path, "texture is not a PNG file")
            maps[key] = path
        if maps["albedo"] is None:
            raise InputError(doc_path, f"material {m['name']!r} has no albedo texture")
        alpha = m.get("alpha", "OPAQUE")
        if alpha not in ALPHA_MODES:
            raise InputError(doc_path, f"material {m['name']!r}: alpha must be one of {ALPHA_MODES}")
        out.append(Material(m["name"], list(m["parts"]), int(m["tile"]), maps["albedo"], maps["normal"], alpha))
    return out


def load_rig(root: str | Path, textures: str | Path, model_dir: str | Path | None = None) -> Rig:
    """Load and check a rig folder and its textures folder (head-textures: textures.json's
    materials and their maps). The topology (UVs, parts) comes from the model package
    named in rig.json unless ``model_dir`` is given. InputError on anything inconsistent."""
    root, textures = Path(root), Path(textures)
    for d, what in ((root, "rig"), (textures, "textures (head-textures)")):
        if not d.is_dir():
            raise InputError(d, f"{what} folder not found")
    doc = _read_doc(root / "rig.json", RIG_FORMAT, ("model", "targets", "reference"))
    tex_doc = _read_doc(textures / "textures.json", TEXTURES_FORMAT, ("materials",))
    ref = doc["reference"]
    m2c = ref.get("model_to_camera") if isinstance(ref, dict) else None
    if not isinstance(m2c, list) or len(m2c) != 16 or "frame" not in ref:
        raise InputError(root / "rig.json", "reference needs frame and model_to_camera (16 floats, row-major)")
    model_path = Path(model_dir) if model_dir is not None else Path(doc["model"])
    if not model_path.is_absolute() and not model_path.exists():
        model_path = root / model_path
    model = package.load(model_path)
    mesh = artefacts.read_ply(root / "neutral.ply")
    neutral = mesh["vertices"]
    if len(neutral) != model.n_vertices:
        raise InputError(root / "neutral.ply", f"{len(neutral)} vertices, the model {model_path} has {model.n_vertices}")
    try:
        targets = np.load(root / "targets.npy", mmap_mode="r")
    except FileNotFoundError:
        raise InputError(root / "targets.npy", "file not found") from None
    except ValueError as e:
        raise InputError(root / "targets.npy", f"not a numpy array file ({e})") from None
    names = list(doc["targets"])
    want = (len(names), len(neutral), 3)
    if targets.shape != want:
        raise InputError(root / "targets.npy", f"shape {targets.shape}, expected {want} (targets of rig.json x vertices x 3)")
    targets = np.asarray(targets, np.float32)
    if not np.isfinite(targets).all() or not np.isfinite(neutral).all():
        raise InputError(root, "neutral.ply or targets.npy holds non-finite values")
    materials = _materials(textures / "textures.json", tex_doc["materials"], model.part_names)
    return Rig(root, textures, doc, neutral, targets, names, model, materials)


def load_hair(root: str | Path) -> Hair:
    """Load and check a hair folder (contract: hair.json, hair.npz, hair_albedo.png)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "hair folder not found")
    _read_doc(root / "hair.json", HAIR_FORMAT, ())
    try:
        z = np.load(root / "hair.npz")
        v, n, uv, t = (np.asarray(z[k]) for k in ("vertices", "normals", "uv", "triangles"))
    except FileNotFoundError:
        raise InputError(root / "hair.npz", "file not found") from None
    except (KeyError, ValueError, OSError) as e:
        raise InputError(root / "hair.npz", f"incomplete or corrupt ({e})") from None
    h = len(v)
    if v.shape != (h, 3) or n.shape != (h, 3) or uv.shape != (h, 2) or t.ndim != 2 or t.shape[1] != 3:
        raise InputError(root / "hair.npz", "vertices (H,3), normals (H,3), uv (H,2), triangles (T,3) expected")
    if len(t) and (t.min() < 0 or t.max() >= h):
        raise InputError(root / "hair.npz", "triangle indices out of range")
    albedo = root / "hair_albedo.png"
    if not albedo.is_file():
        raise InputError(albedo, "file not found")
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
    return Hair(root, v.astype(np.float32), n.astype(np.float32), uv.astype(np.float32), t.astype(np.int32), albedo)
