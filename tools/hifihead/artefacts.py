"""Reading and writing the project's artefacts: JSON, PLY, EXR, PNG/JPEG, NPY/NPZ and bytes.

Conventions (the same for every stage):
- lengths in metres; camera coordinates follow OpenCV (x right, y down, z forward);
- images in memory are numpy arrays, colour in RGB order, shape (H, W, 3);
- depth and other float maps are EXR, float32 unless half precision is asked for;
- every JSON artefact carries a ``format`` field naming its schema in ``data_schema/``;
- every writer is atomic: it writes to a temporary name beside the target and renames, so a
  failed stage never leaves a partial file that Snakemake could mistake for a finished one;
- a fault of the machine (no space, no permission, a read-only file system, a file in the way)
  while writing, or renaming, raises ``OutputError(path, reason)``, the path as the user will
  look for it and the operating system's words: one ``error:`` line from the CLI, exit 2;
- the same inputs give byte-identical files (no timestamps in EXR headers or zip entries).
See docs/faults.md.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from plyfile import PlyData, PlyElement

from .errors import InputError, Interrupted, OutputError, interrupts_deferred
from .schemas import validate_format

# mkstemp/mkdtemp create private (0600/0700) entries; finished artefacts get the usual mode.
_UMASK = os.umask(0)
os.umask(_UMASK)


# --- atomic outputs -------------------------------------------------------------------------
#
# A temporary output is named after its target and this process (``.NAME.PID.XXXXXXXX.tmp``
# for a folder, ``.STEM.PID.XXXXXXXX.tmpSUFFIX`` for a file), so one left behind by a process
# that was killed outright (SIGKILL, power loss) is recognised and removed by the next write of
# the same target. Every OSError about a temporary output becomes an OutputError naming the
# path the user will look for, with the operating system's reason.

# errors of a write that name no file (a full disk seen by write(), not by open())
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO}
# this process's temporary outputs being written: nothing stale can be inside them
_OPEN_TEMPORARIES: set[Path] = set()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _remove_stale_temporaries(parent: Path, prefix: str, suffix: str) -> None:
    """Remove ``parent/PREFIX.PID.XXXXXXXX<suffix>`` entries whose process is gone (this machine's
    process table: a folder written from several machines at once is not supported)."""
    pattern = re.compile(rf"{re.escape(prefix)}\.(\d+)\.[a-z0-9_]{{8}}{re.escape(suffix)}")
    try:
        names = os.listdir(parent)
    except OSError:
        return
    for name in names:
        m = pattern.fullmatch(name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            stale = parent / name
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale, ignore_errors=True)
            else:
                with contextlib.suppress(OSError):
                    stale.unlink()


def _cannot_create(path: Path, e: OSError) -> OutputError:
    """The OutputError for a target whose temporary output cannot even be created."""
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return OutputError(path, f"cannot write it: {ancestor} is a file, not a folder")
    where = Path(os.fsdecode(e.filename)).parent if e.filename else path.parent
    return OutputError(path, f"cannot write it in {where}: {e.strerror or e}")


def _start_output(path: Path, prefix: str, suffix: str, make) -> tuple[Path, list[Path]]:
    """Create the temporary output for ``path`` with ``make(prefix=, suffix=, dir=)``; returns
    it and the missing parent folders it created (deepest first), removed again on failure."""
    created = [p for p in path.parents if not os.path.lexists(p)]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not any(_under(path, t) for t in _OPEN_TEMPORARIES):   # (a listdir per frame otherwise)
            _remove_stale_temporaries(path.parent, prefix, suffix)
        return Path(make(prefix=f"{prefix}.{os.getpid()}.", suffix=suffix, dir=path.parent)), created
    except OSError as e:
        _remove_empty(created)
        raise _cannot_create(path, e) from None


def _remove_empty(folders: list[Path]) -> None:
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:                         # not empty (another job writes there) or gone
            break


def _check_no_file_in_the_way(folder: Path) -> None:
    if os.path.lexists(folder) and not folder.is_dir():
        raise OutputError(folder, "cannot write the folder: a file is in the way (remove it or choose another name)")


def check_output_place(path: str | Path, folder: bool = False) -> None:
    """Raise the OutputError that writing ``path`` would end in because of where it is: a file
    in the way of its parent (or of ``path`` itself, a ``folder``), a read-only or unwritable
    place. Creates nothing that stays (a probe file in the nearest existing folder, removed at
    once), so a stage can check before hours of work, and bad input still leaves nothing."""
    path = Path(path)
    if folder:
        _check_no_file_in_the_way(path)
    ancestor = path.parent
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    try:
        _remove(Path(_mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=ancestor)))
    except OSError as e:
        raise _cannot_create(path, e) from None


def _under(p: Path, root: Path) -> Path | None:
    """``p`` relative to ``root``, or None when it is not inside it."""
    try:
        return p.relative_to(root)
    except ValueError:
        return None


def _as_output_error(e: BaseException, tmp: Path, path: Path) -> BaseException:
    """The exception to raise for ``e`` from inside the temporary output ``tmp`` of ``path``:
    an OSError about ``tmp`` (or a write fault naming no file) becomes an OutputError, an
    OutputError or InputError naming something inside ``tmp`` is renamed to the final path;
    anything else (an input that cannot be read, a bug) is returned unchanged."""
    if isinstance(e, (OutputError, InputError)) and e.path is not None:
        rel = _under(e.path, tmp)
        if rel is not None:
            return type(e)(path / rel if rel.parts else path, e.problem)
        return e
    if not isinstance(e, OSError):
        return e
    if e.errno is None and e.filename is None:
        # numpy's tofile (np.save to a file) reports a short write without errno: ask the OS
        cause = _write_fault(tmp / ".probe" if tmp.is_dir() else tmp, 1 << 20)
        return OutputError(path, f"cannot write it: {cause}") if cause else e
    if e.filename is not None:
        rel = _under(Path(os.fsdecode(e.filename)), tmp)
        if rel is None:
            return e
        where = path / rel if rel.parts else path
    elif e.errno in _WRITE_ERRNOS:
        where = path
    else:
        return e
    return OutputError(where, f"cannot write it: {e.strerror or e}")


def _remove(p: Path) -> None:
    """Remove a file, a link or a whole folder, ignoring what is already gone."""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            p.unlink()


def _finish_output(tmp: Path, path: Path, mode: int) -> None:
    """chmod the finished temporary output and rename it to ``path``; a folder replaces an old
    one whole (moved aside first: a rename cannot replace a non-empty folder)."""
    try:
        os.chmod(tmp, mode & ~_UMASK)
        if tmp.is_dir() and os.path.lexists(path):
            old = path.with_name(f".{path.name}.{os.getpid()}.previous.tmp")
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except OSError:
                os.replace(old, path)           # keep the previous output where it was
                raise
            _remove(old)
        else:
            os.replace(tmp, path)
    except OSError as e:
        raise OutputError(path, f"cannot move the finished output into place: {e.strerror or e}") from None


@contextlib.contextmanager
def _atomic(path: Path, tmp: Path, created: list[Path], mode: int) -> Iterator[Path]:
    """Yield ``tmp``; rename it to ``path`` on success, else remove it and the parent folders
    ``created`` for it. Interruptions wait while the target is replaced or the temporary removed."""
    finished = False
    _OPEN_TEMPORARIES.add(tmp)
    try:
        yield tmp
        with interrupts_deferred():
            _finish_output(tmp, path, mode)
            finished = True
    except BaseException as e:
        if isinstance(e, Interrupted) and not finished:    # name the outermost output only
            e.outputs[:] = [p for p in e.outputs if _under(p, tmp) is None] + [path]
        err = _as_output_error(e, tmp, path)
        if err is e:
            raise
        raise err from None
    finally:
        _OPEN_TEMPORARIES.discard(tmp)
        if not finished:
            with interrupts_deferred():
                _remove(tmp)
                _remove_empty(created)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it to ``path`` on success.

    OS errors about the temporary file or the rename raise OutputError naming ``path``;
    the temporary file is removed whatever happens (an interruption included).
    """
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        raise OutputError(path, "cannot write it: a folder is in the way")
    tmp, created = _start_output(path, f".{path.stem}", f".tmp{path.suffix}", _mkstemp)
    with _atomic(path, tmp, created, 0o666) as t:
        yield t


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` whole.

    OS errors about anything written inside it (``np.save`` and ``open()`` included) and about
    the final rename raise OutputError naming the final path; the temporary folder is removed
    whatever happens, and an :class:`Interrupted` passing through lists ``path`` in ``outputs``.
    """
    path = Path(path)
    _check_no_file_in_the_way(path)
    tmp, created = _start_output(path, f".{path.name}", ".tmp", tempfile.mkdtemp)
    with _atomic(path, tmp, created, 0o777) as t:
        yield t


def _mkstemp(prefix: str, suffix: str, dir: Path) -> str:
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=dir)
    os.close(fd)
    return name


def write_bytes(path: str | Path, data: bytes | bytearray | memoryview, atomic: bool = True) -> None:
    """Write encoded bytes (a JPEG as captured, a GLB, a zip) to ``path``, atomically
    (``atomic=False``: in place, inside a folder written atomically, see ``write_exr``)."""
    if not atomic:
        Path(path).write_bytes(data)
        return
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """Write one array as ``.npy`` (``np.load`` reads it), atomically."""
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asanyarray(array), allow_pickle=False)


def write_npz(path: str | Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Write named arrays as ``.npz`` (``np.load`` reads it), atomically. Byte-identical on a
    rerun: ``np.savez`` dates its zip entries 1980-01-01, not the time of writing."""
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        (np.savez_compressed if compress else np.savez)(f, allow_pickle=False, **arrays)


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
# OpenCV, OpenEXR and OpenImageIO are imported by the functions that use them: a stage that
# only moves JSON and PLY files (export) skips their ~0.15 s


def read_image(path: str | Path) -> np.ndarray:
    """Read a PNG/JPEG as RGB uint8 (H, W, 3), or 16-bit/greyscale as stored (H, W)."""
    import cv2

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
    import cv2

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
    import cv2

    path = Path(path)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix, img, params)
    if not ok:
        raise ValueError(f"cannot encode {path.suffix} image of shape {img.shape} {img.dtype}")
    write_bytes(path, buf.tobytes())


# OpenEXR's lossless compressions by the names write_exr takes (OpenEXR's constant names)
_EXR_COMPRESSION = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION",
                    "zip": "ZIP_COMPRESSION", "piz": "PIZ_COMPRESSION"}


def _exr_threads(values: int) -> int:
    """OpenEXR's pool compresses a file's line blocks in parallel: maps of 2^19 values and more
    (a 512 px RGB map and up) on two threads, for less wall at about the same CPU, smaller ones
    in the caller (for a 640x480 depth map the pool's overhead outweighs its work;
    ``scripts/bench_exr.py`` times both choices)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return 2 if values >= 1 << 19 and cores >= 2 else 0


def write_exr(path: str | Path, data: np.ndarray, half: bool = False,
              channels: tuple[str, ...] | None = None, compression: str = "zip", atomic: bool = True) -> None:
    """Write a float map (H, W) or (H, W, C) as a scanline EXR, atomically: ZIP-compressed, or
    with another of OpenEXR's lossless ``compression`` ("rle", "none", "zips", "piz").
    ``atomic=False`` writes in place, for files inside a folder that is itself written
    atomically (``atomic_dir``): its rename publishes them all at once, and a temporary file
    and a rename per file cost ~0.6 ms of CPU each (ingest writes 240 depth maps).

    Written by the OpenEXR library's own binding (read back by OpenImageIO, ``read_exr``): the
    same pixels as OpenImageIO's writer at 10-45 % less CPU and no more wall (a 640x480 depth
    map 15.1 -> 8.2 ms of CPU, a 2048 px half RGB map 816 -> 634 ms; scripts/bench_exr.py),
    and a header with no time in it. Default channel names: Y for one channel, R,G,B(,A) for
    three or four.
    """
    data = np.asarray(data)
    if data.ndim not in (2, 3):
        raise ValueError(f"an EXR holds (H, W) or (H, W, C) maps, not shape {data.shape}")
    c = 1 if data.ndim == 2 else data.shape[2]
    if channels is None:
        channels = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(c) or tuple(f"C{i}" for i in range(c))
    if len(channels) != c:
        raise ValueError(f"{len(channels)} channel names for {c} channels")
    if compression not in _EXR_COMPRESSION:
        raise ValueError(f"EXR compression {compression!r}: one of {', '.join(_EXR_COMPRESSION)}")
    dtype = np.float16 if half else np.float32
    planes = data.reshape(data.shape[0], data.shape[1], c)
    with np.errstate(over="ignore"):            # beyond half's range is inf, as any EXR writer makes it
        pixels = {name: np.ascontiguousarray(planes[:, :, i], dtype) for i, name in enumerate(channels)}
    import OpenEXR

    header = {"compression": getattr(OpenEXR, _EXR_COMPRESSION[compression]), "type": OpenEXR.scanlineimage}
    threads = _exr_threads(planes.size)
    if OpenEXR.global_thread_count() != threads:
        OpenEXR.set_global_thread_count(threads)
    with (atomic_file(path) if atomic else contextlib.nullcontext(Path(path))) as tmp:
        try:
            with OpenEXR.File(header, pixels) as exr:
                exr.write(str(tmp))
        except (RuntimeError, ValueError, OSError) as e:
            # OpenEXR's message has the OS's words but no errno: take the OS's reason by trying
            cause = _write_fault(tmp, planes.size * np.dtype(dtype).itemsize)
            message = str(e).replace(os.path.abspath(tmp), os.path.abspath(path)).replace(str(tmp), str(path)).strip()
            raise OutputError(path, f"cannot write EXR: {cause or 'write failed'}"
                                    + (f" (OpenEXR: {message})" if message else "")) from None


def _write_fault(path: Path, nbytes: int) -> str | None:
    """The operating system's reason why ``nbytes`` more cannot be written to ``path``, found by
    trying (OpenEXR and numpy report a failed write without errno); None if the write succeeds."""
    try:
        with open(path, "ab") as f:
            f.write(bytes(min(nbytes + (1 << 16), 1 << 26)))
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        return e.strerror or str(e)
    return None


def _open_exr(path: Path):
    """OpenImageIO's reader of ``path``; a file it cannot open is the InputError naming it."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(path, f"cannot be read as EXR ({oiio.geterror().strip() or 'missing or corrupt'})")
    return inp


def exr_shape(path: str | Path) -> tuple[int, int, int]:
    """(height, width, channels) of an EXR from its header (no pixels read)."""
    inp = _open_exr(Path(path))
    try:
        spec = inp.spec()
        return spec.height, spec.width, spec.nchannels
    finally:
        inp.close()


def read_exr(path: str | Path, rows: tuple[int, int] | None = None) -> np.ndarray:
    """Read an EXR as float32: (H, W) for one channel, else (H, W, C). ``rows`` (r0, r1): only
    those scanlines are decoded (a scanline file decodes block by block: RLE one line a block),
    the others are 0."""
    import OpenImageIO as oiio

    path = Path(path)
    inp = _open_exr(path)
    try:
        spec = inp.spec()
        if rows is None or spec.tile_width:
            data = inp.read_image(format=oiio.FLOAT)
        else:
            r0, r1 = max(0, int(rows[0])), min(spec.height, int(rows[1]))
            data = np.zeros((spec.height, spec.width, spec.nchannels), np.float32)
            if r1 > r0:
                band = inp.read_scanlines(0, 0, spec.y + r0, spec.y + r1, 0, 0, spec.nchannels, oiio.FLOAT)
                if band is None or not isinstance(band, np.ndarray):
                    data = None
                else:
                    data[r0:r1] = band.reshape(r1 - r0, spec.width, spec.nchannels)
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
