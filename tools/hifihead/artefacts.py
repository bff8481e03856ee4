"""Reading and writing the project's artefacts: JSON, PLY, EXR and PNG/JPEG.

Conventions (the same for every stage):
- lengths in metres; camera coordinates follow OpenCV (x right, y down, z forward);
- images in memory are numpy arrays, colour in RGB order, shape (H, W, 3);
- depth and other float maps are EXR, float32 unless half precision is asked for;
- every JSON artefact carries a ``format`` field naming its schema in ``data_schema/``;
- every writer is atomic: it writes to a temporary name beside the target and renames, so a
  failed stage never leaves a partial file that Snakemake could mistake for a finished one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import OpenImageIO as oiio
from plyfile import PlyData, PlyElement

from .errors import InputError
from .schemas import validate_format

# mkstemp/mkdtemp create private (0600/0700) entries; finished artefacts get the usual mode.
_UMASK = os.umask(0)
os.umask(_UMASK)


# --- atomic outputs -------------------------------------------------------------------------

@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it to ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# --- JSON -----------------------------------------------------------------------------------

def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | Path, obj: Mapping[str, Any], format_name: str | None = None) -> None:
    """Write a JSON artefact atomically; with ``format_name``, set and validate its schema."""
    data = json.loads(json.dumps(obj, default=_json_default))
    if format_name is not None:
        data = {"format": format_name, **{k: v for k, v in data.items() if k != "format"}}
        validate_format(data, format_name, path)
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n")


def read_json(path: str | Path, format_name: str | None = None) -> dict[str, Any]:
    """Read a JSON artefact; with ``format_name``, check its format field and schema."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON ({e})") from None
    if format_name is not None:
        if not isinstance(data, dict):
            raise InputError(path, "expected a JSON object")
        validate_format(data, format_name, path)
    return data


# --- images ---------------------------------------------------------------------------------

def read_image(path: str | Path) -> np.ndarray:
    """Read a PNG/JPEG as RGB uint8 (H, W, 3), or 16-bit/greyscale as stored (H, W)."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot be read as an image (missing, truncated or not an image)")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def decode_image(data: bytes, source: str | Path) -> np.ndarray:
    """Decode encoded image bytes (JPEG/PNG) to RGB uint8; ``source`` names it in errors."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(source, "cannot be decoded as an image")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def encoded_image_size(data: bytes, source: str | Path) -> tuple[int, int]:
    """(height, width) of encoded image bytes from the header alone (no pixel decode)."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
    except (UnidentifiedImageError, OSError):
        raise InputError(source, "cannot be decoded as an image") from None
    return h, w


def write_image(path: str | Path, img: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB(A) or greyscale uint8/uint16 image as PNG or JPEG (by suffix), atomically."""
    path = Path(path)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix, img, params)
    if not ok:
        raise ValueError(f"cannot encode {path.suffix} image of shape {img.shape} {img.dtype}")
    with atomic_file(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def write_exr(path: str | Path, data: np.ndarray, half: bool = False,
              channels: tuple[str, ...] | None = None) -> None:
    """Write a float map (H, W) or (H, W, C) as a ZIP-compressed EXR, atomically.

    Default channel names: Y for one channel, R,G,B(,A) for three or four.
    """
    data = np.ascontiguousarray(data, dtype=np.float16 if half else np.float32)
    h, w = data.shape[:2]
    c = 1 if data.ndim == 2 else data.shape[2]
    if channels is None:
        channels = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(c) or tuple(f"C{i}" for i in range(c))
    spec = oiio.ImageSpec(w, h, c, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = channels
    spec.attribute("compression", "zip")
    with atomic_file(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise OSError(f"{path}: cannot open EXR for writing: {oiio.geterror()}")
        # OpenImageIO 3.2 writes a 2-D array's pixels scrambled; (H, W, C) writes them right
        ok = out.write_image(data.reshape(h, w, c))
        out.close()
        if not ok:
            raise OSError(f"{path}: EXR write failed: {oiio.geterror()}")


def exr_shape(path: str | Path) -> tuple[int, int, int]:
    """(height, width, channels) of an EXR from its header (no pixels read)."""
    path = Path(path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(path, f"cannot be read as EXR ({oiio.geterror().strip() or 'missing or corrupt'})")
    try:
        spec = inp.spec()
        return spec.height, spec.width, spec.nchannels
    finally:
        inp.close()


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR as float32: (H, W) for one channel, else (H, W, C)."""
    path = Path(path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(path, f"cannot be read as EXR ({oiio.geterror().strip() or 'missing or corrupt'})")
    try:
        data = inp.read_image(format=oiio.FLOAT)
    finally:
        inp.close()
    if data is None or not isinstance(data, np.ndarray):
        raise InputError(path, "EXR pixel data is truncated or corrupt")
    return data[:, :, 0] if data.ndim == 3 and data.shape[2] == 1 else data


# --- PLY ------------------------------------------------------------------------------------

def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None,
              colors: np.ndarray | None = None, normals: np.ndarray | None = None,
              vertex_attributes: Mapping[str, np.ndarray] | None = None) -> None:
    """Write a binary little-endian PLY mesh or point cloud (metres), atomically.

    vertices: (N, 3) float; faces: (F, 3) int; colors: (N, 3) uint8 RGB; normals: (N, 3);
    vertex_attributes: extra per-vertex float32 scalars (e.g. ``error_mm``).
    """
    vertices = np.asarray(vertices, np.float32)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    columns = [vertices[:, 0], vertices[:, 1], vertices[:, 2]]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
        columns += list(np.asarray(normals, np.float32).T)
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += list(np.asarray(colors, np.uint8).T)
    for name, values in (vertex_attributes or {}).items():
        fields.append((name, "f4"))
        columns.append(np.asarray(values, np.float32))
    vert = np.empty(len(vertices), dtype=[(n, "<" + t) for n, t in fields])
    for (name, _), col in zip(fields, columns):
        vert[name] = col
    # Written directly (plyfile writes list properties row by row: 0.3 s for 50k faces).
    types = {"f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vert)}"]
    header += [f"property {types[t]} {name}" for name, t in fields]
    body = [vert.tobytes()]
    if faces is not None:
        face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"], face["i"] = 3, np.asarray(faces, np.int32)
        header += [f"element face {len(face)}", "property list uchar int vertex_indices"]
        body.append(face.tobytes())
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header + ["end_header"]) + "\n").encode("ascii"))
        for b in body:
            f.write(b)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY: ``vertices`` (N, 3), and ``faces`` (F, 3), ``colors``, ``normals`` if present."""
    path = Path(path)
    try:
        fast = _read_triangle_ply(path)
        if fast is not None:
            v, faces = fast
        else:
            ply = PlyData.read(str(path))
            v = ply["vertex"].data
            faces = np.stack(ply["face"].data["vertex_indices"]) if "face" in ply else None
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except Exception as e:  # plyfile raises several types for malformed files
        raise InputError(path, f"not a valid PLY file ({e})") from None
    out = {"vertices": np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)}
    names = v.dtype.names
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([v["nx"], v["ny"], v["nz"]], axis=1)
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([v["red"], v["green"], v["blue"]], axis=1)
    if faces is not None:
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError(path, "faces must be triangles")
        out["faces"] = faces.astype(np.int64)
    return out


_PLY_SCALARS = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
                "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
                "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_triangle_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Fast path of :func:`read_ply` for the common layout: binary little-endian, a vertex
    element of scalars, then optionally a face element whose every list holds 3 indices
    (checked). Returns (vertex records, faces (F, 3)) or None for anything else (plyfile
    reads those; it parses list properties row by row, 0.4 s for 50k faces)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        return None
    lines = data[:end].decode("ascii", "replace").split("\n")[1:]
    elements: list[list] = []                 # [name, count, [(prop, dtype) | ("list", count_t, idx_t)]]
    for line in lines:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            if w[1:] != ["binary_little_endian", "1.0"]:
                return None
        elif w[0] == "element":
            elements.append([w[1], int(w[2]), []])
        elif w[0] == "property" and elements:
            if w[1] == "list":
                if w[2] not in _PLY_SCALARS or w[3] not in _PLY_SCALARS:
                    return None
                elements[-1][2].append(("list", _PLY_SCALARS[w[2]], _PLY_SCALARS[w[3]]))
            elif w[1] in _PLY_SCALARS:
                elements[-1][2].append((w[2], _PLY_SCALARS[w[1]]))
            else:
                return None
        else:
            return None
    if not elements or elements[0][0] != "vertex" or any(p[0] == "list" for p in elements[0][2]):
        return None
    if len(elements) > 2 or (len(elements) == 2 and (elements[1][0] != "face" or len(elements[1][2]) != 1
                                                     or elements[1][2][0][0] != "list")):
        return None
    vdtype = np.dtype([(n, "<" + t) for n, t in elements[0][2]])
    body = memoryview(data)[end + len(b"end_header\n"):]
    nv = elements[0][1]
    if len(body) < nv * vdtype.itemsize:
        raise ValueError("file ends inside the vertex data")
    verts = np.frombuffer(body, vdtype, nv)
    if len(elements) == 1:
        return verts, None
    _, count_t, idx_t = elements[1][2][0]
    fdtype = np.dtype([("n", "<" + count_t), ("i", "<" + idx_t, (3,))])
    rest = body[nv * vdtype.itemsize:]
    nf = elements[1][1]
    if len(rest) != nf * fdtype.itemsize:
        return None                            # not all triangles (or trailing data): general reader
    faces = np.frombuffer(rest, fdtype, nf)
    if not np.all(faces["n"] == 3):
        return None
    return verts, faces["i"]
