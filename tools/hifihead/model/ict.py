"""Import the ICT Face Model Light (github.com/ICT-VGL/ICT-FaceKit, MIT) as a model package.

The source is read as published: a checkout, its ``FaceXModel/`` folder, or an archive of
either (``.tar.xz``, ``.tar.gz``, ``.zip``, e.g. GitHub's source archive), streamed in one pass.
ICT units are centimetres; the package is in metres. Identity shapes are stored in the source
as full meshes, one per PCA mode at +1 standard deviation, so a mode is mesh - neutral.
"""

from __future__ import annotations

import hashlib
import json
import tarfile
import zipfile
from collections.abc import Iterator
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError
from ..progress import progress
from . import package, regions
from .ict_source import ICT_ARCHIVE_URL, ICT_COMMIT, locate_source  # noqa: F401 (re-exported)
from .obj import read_obj, read_positions, triangulate
from .package import MorphableModel
from .topology import mirror_map

CM = 0.01  # ICT centimetres -> metres
N_VERTICES = 26719
N_IDENTITY = 100

# Geometry parts, inclusive vertex index ranges, from the ICT-FaceKit README ("Face Model Topology").
PARTS = {
    "face": (0, 9408), "head_neck": (9409, 11247), "mouth_socket": (11248, 13293),
    "eye_socket_left": (13294, 13677), "eye_socket_right": (13678, 14061),
    "gums_tongue": (14062, 17038), "teeth": (17039, 21450),
    "eyeball_left": (21451, 23020), "eyeball_right": (23021, 24590),
    "lacrimal_left": (24591, 24794), "lacrimal_right": (24795, 24998),
    "eye_blend_left": (24999, 25022), "eye_blend_right": (25023, 25046),
    "eye_occlusion_left": (25047, 25198), "eye_occlusion_right": (25199, 25350),
    "eyelashes_left": (25351, 26034), "eyelashes_right": (26035, 26718),
}
# Sub-parts from the README's "Face Area Details" and "Eyeball Details" tables.
SUBPARTS = {
    "face_narrow": (0, 6705),
    "sclera_left": (21451, 22220), "iris_left": (22221, 23020),
    "sclera_right": (23021, 23790), "iris_right": (23791, 24590),
}
# README "Facial Landmarks": Multi-PIE 68 order; the model's right side is the subject's right.
LANDMARKS_68 = [
    1225, 1888, 1052, 367, 1719, 1722, 2199, 1447, 966, 3661, 4390, 3927, 3924, 2608, 3272, 4088,
    3443, 268, 493, 1914, 2044, 1401, 3615, 4240, 4114, 2734, 2509, 978, 4527, 4942, 4857, 1140,
    2075, 1147, 4269, 3360, 1507, 1542, 1537, 1528, 1518, 1511, 3742, 3751, 3756, 3721, 3725,
    3732, 5708, 5695, 2081, 0, 4275, 6200, 6213, 6346, 6461, 5518, 5957, 5841, 5702, 5711, 5533,
    6216, 6207, 6470, 5517, 5966]
JAWLINES = {
    "jawline_right": [1278, 1272, 12, 1834, 243, 781, 2199, 1447],          # replaces Multi-PIE 0-7
    "jawline_left": [3661, 4390, 3022, 2484, 4036, 2253, 3490, 3496],       # replaces Multi-PIE 9-16
    "jawline_right_extended": [1280, 1278, 1275, 1272, 1248, 12, 820, 1834, 1902, 243, 844, 781,
                               1673, 2199, 801, 1447, 800],
    "jawline_left_extended": [3041, 3661, 3042, 4390, 3880, 3022, 3085, 2484, 4102, 4036, 3061,
                              2253, 3466, 3490, 3493, 3496, 3498],
}
# Parts that are their own mirror image, and left/right pairs, for the symmetry map.
SELF_SYMMETRIC = ["face", "head_neck", "mouth_socket", "gums_tongue", "teeth"]
LEFT_RIGHT = ["eye_socket", "eyeball", "lacrimal", "eye_blend", "eye_occlusion", "eyelashes"]

# ICT splits some ARKit shapes into halves; ARKit names for export (None: no ARKit twin).
_ARKIT_SPECIAL = {"browInnerUp_L": "browInnerUp", "browInnerUp_R": "browInnerUp",
                  "cheekPuff_L": "cheekPuff", "cheekPuff_R": "cheekPuff",
                  "cheekRaiser_L": None, "cheekRaiser_R": None,
                  "PupilDilate_L": None, "PupilDilate_R": None}


def arkit_name(ict_name: str) -> str | None:
    """ARKit blendshape name of an ICT expression (``eyeBlink_L`` -> ``eyeBlinkLeft``)."""
    if ict_name in _ARKIT_SPECIAL:
        return _ARKIT_SPECIAL[ict_name]
    if ict_name.endswith("_L"):
        return ict_name[:-2] + "Left"
    if ict_name.endswith("_R"):
        return ict_name[:-2] + "Right"
    return ict_name


def _index_range(r: tuple[int, int]) -> list[int]:
    return list(range(r[0], r[1] + 1))


# --- reading the source -------------------------------------------------------------------

def _wanted(rel: PurePosixPath) -> bool:
    return (rel.suffix in (".obj", ".json") and rel.parent.name == "FaceXModel") or rel.name in ("LICENSE", "README.md")


def _members(src: Path) -> Iterator[tuple[PurePosixPath, bytes]]:
    """(path inside the source, bytes) of the files the import needs, in one pass."""
    if src.is_dir():
        root = src.parent if src.name == "FaceXModel" else src
        for f in sorted(root.rglob("*")):
            rel = PurePosixPath(f.relative_to(root).as_posix())
            if f.is_file() and _wanted(rel):
                yield rel, f.read_bytes()
        return
    if not src.is_file():
        raise InputError(src, "no such file or folder")
    if zipfile.is_zipfile(src):
        with zipfile.ZipFile(src) as z:
            for info in z.infolist():
                rel = PurePosixPath(info.filename)
                if not info.is_dir() and _wanted(rel):
                    yield rel, z.read(info)
        return
    started = False
    try:
        with tarfile.open(src, "r|*") as tar:  # stream mode: one sequential pass over the archive
            for member in tar:
                started = True
                rel = PurePosixPath(member.name)
                if member.isfile() and _wanted(rel):
                    yield rel, tar.extractfile(member).read()
    except (EOFError, OSError, tarfile.TarError) as e:
        if not started and isinstance(e, tarfile.ReadError) and "end of data" not in str(e):
            raise InputError(src, f"not a tar/zip archive or an ICT-FaceKit folder ({e})") from None
        raise InputError(src, f"truncated or corrupt archive ({e})") from None


def read_source(src: str | Path) -> dict:
    """Raw ICT data: neutral mesh, identity and expression meshes (cm), config, license."""
    src = Path(src)
    neutral = None
    shapes: dict[str, np.ndarray] = {}
    config = license_text = None
    for rel, data in progress(_members(src), desc="reading ICT-FaceKit"):
        name = rel.name
        if rel.parent.name == "FaceXModel" and name == "generic_neutral_mesh.obj":
            neutral = read_obj(data)
        elif rel.parent.name == "FaceXModel" and name.endswith(".obj"):
            shapes[name[:-4]] = read_positions(data)
        elif name == "vertex_indices.json":
            config = json.loads(data)
        elif name == "LICENSE" and (license_text is None or rel.parent.name != "FaceXModel"):
            license_text = data
    if neutral is None or config is None:
        raise InputError(src, "not ICT-FaceKit: FaceXModel/generic_neutral_mesh.obj or vertex_indices.json missing")
    if license_text is None:
        raise InputError(src, "ICT-FaceKit LICENSE missing: the MIT license must travel with the model")
    missing = [f"identity{k:03d}" for k in range(N_IDENTITY) if f"identity{k:03d}" not in shapes]
    missing += [e for e in config["expressions"] if e not in shapes]
    if missing:
        raise InputError(src, f"{len(missing)} shape files missing from FaceXModel/, e.g. {missing[0]}.obj")
    if len(neutral.vertices) != N_VERTICES:
        raise InputError(src, f"neutral mesh has {len(neutral.vertices)} vertices, expected {N_VERTICES}")
    bad = [n for n, v in shapes.items() if v.shape != neutral.vertices.shape]
    if bad:
        raise InputError(src, f"{bad[0]}.obj has {len(shapes[bad[0]])} vertices, expected {N_VERTICES}")
    return {"neutral": neutral, "shapes": shapes, "config": config, "license": license_text}


# --- building the package ------------------------------------------------------------------

def build(raw: dict, source: dict) -> MorphableModel:
    """Assemble the model (metres, triangles) and its derived data from ``read_source`` output."""
    neutral = raw["neutral"]
    config = raw["config"]
    if config["idx_to_landmark_verts"] != LANDMARKS_68:
        raise InputError(source["path"], "vertex_indices.json landmarks differ from the ICT README's 68 points")
    mean = neutral.vertices * CM
    triangles, polygon = triangulate(neutral.faces)
    tri_uv, _ = triangulate(neutral.face_uv)

    names = list(PARTS)
    vertex_part = np.zeros(N_VERTICES, np.int16)
    for k, r in enumerate(PARTS.values()):
        vertex_part[r[0]:r[1] + 1] = k
    triangle_part = vertex_part[triangles[:, 0]]

    identity = np.stack([raw["shapes"][f"identity{k:03d}"] for k in range(N_IDENTITY)]) * CM - mean
    expr_names = list(config["expressions"]) + sorted(
        n for n in raw["shapes"] if not n.startswith("identity") and n not in config["expressions"])
    expressions = np.stack([raw["shapes"][n] for n in expr_names]) * CM - mean

    sets = {name: _index_range(r) for name, r in {**PARTS, **SUBPARTS}.items()}
    sets["landmarks68"] = LANDMARKS_68
    sets.update(JAWLINES)
    sets["ict_fitting_vertices"] = sorted(config["idx_to_fitting_verts"])
    sets["ict_rigid_vertices"] = sorted(config["idx_to_rigid_verts"])

    groups = [(np.array(sets[p]), np.array(sets[p])) for p in SELF_SYMMETRIC]
    for p in LEFT_RIGHT:
        left, right = np.array(sets[f"{p}_left"]), np.array(sets[f"{p}_right"])
        groups += [(left, right), (right, left)]
    symmetry, mirror_dist = mirror_map(mean, groups)
    involutive = float((symmetry[symmetry] == np.arange(N_VERTICES)).mean())

    region_weights, region_notes = regions.derive(mean, triangles, sets)

    manifest = {
        "name": "ict-face-model-light",
        "source": source,
        "license": {"file": "LICENSE", "name": "MIT", "holder": "USC Institute for Creative Technologies"},
        "units": "m",
        "frame": "model coordinates: x to the subject's left, y up, z out of the face (right-handed)",
        "n_vertices": N_VERTICES,
        "n_triangles": int(len(triangles)),
        "n_polygons": int(len(neutral.faces)),
        "topology": {"file": "topology.npz", "triangulation": "quad (a,b,c,d) -> (a,b,c), (a,c,d)",
                     "uv_layout": "UDIM: tile = floor(u); tile 0 holds the face and eyes, tile 1 the back of the head",
                     "parts": names},
        "mean": {"file": "mean.ply"},
        "identity": {"file": "identity.npy", "count": N_IDENTITY,
                     "coefficients": "standard normal: each mode is one standard deviation"},
        "expressions": {"file": "expressions.npy", "count": len(expr_names), "names": expr_names,
                        "arkit_names": [arkit_name(n) for n in expr_names],
                        "weights": "0 (neutral) to 1 (full expression), offsets from the neutral mesh"},
        "vertex_sets": {"file": "vertex_sets.json", "names": sorted(sets)},
        "symmetry": {"file": "symmetry.npy",
                     "derivation": "nearest vertex to each vertex's x-mirror image within its own part "
                                   "(or its left/right twin part) on the mean shape",
                     "residual_mm": {"mean": round(float(mirror_dist.mean()) * 1e3, 4),
                                     "p99": round(float(np.percentile(mirror_dist, 99)) * 1e3, 4),
                                     "max": round(float(mirror_dist.max()) * 1e3, 4)},
                     "involutive_fraction": round(involutive, 5)},
        "regions": {"file": "regions.npz", "definitions": region_notes},
    }
    return MorphableModel(mean=mean.astype(np.float32), triangles=triangles.astype(np.int32),
                          uv=neutral.uv.astype(np.float32), triangle_uv=tri_uv.astype(np.int32),
                          triangle_part=triangle_part, polygon_of_triangle=polygon.astype(np.int32),
                          part_names=names, identity=identity.astype(np.float32),
                          expressions=expressions.astype(np.float32), expression_names=expr_names,
                          vertex_sets=sets, regions=region_weights, symmetry=symmetry.astype(np.int32),
                          manifest=manifest)


def _sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def import_ict(src: str | Path, out: str | Path) -> Path:
    """Read the ICT Face Model Light from ``src`` and write the model package ``out``."""
    src = Path(src)
    raw = read_source(src)
    source = {"kind": "ict-facekit", "path": str(src.resolve()), "sha256": _sha256(src)}
    model = build(raw, source)
    return package.save(model, Path(out), {"LICENSE": raw["license"]})
