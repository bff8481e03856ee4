"""Record3D ``.r3d`` exports (iPhone app; TrueDepth front camera or LiDAR back camera).

An ``.r3d`` is a ZIP archive holding::

    metadata      JSON: w, h (colour size), dw, dh (depth size), K (3x3 intrinsics of the
                  colour image as 9 floats, column-major: fx = K[0], fy = K[4], cx = K[6],
                  cy = K[7]), fps, cameraType, poses (per frame qx qy qz qw tx ty tz; identity
                  for the TrueDepth camera), optionally frameTimestamps (seconds)
    rgbd/N.jpg    colour, w x h
    rgbd/N.depth  LZFSE-compressed little-endian float32 depth in metres, dh x dw row-major,
                  NaN where the sensor has none
    rgbd/N.conf   optional LZFSE-compressed uint8 confidence 0-2, dh x dw (LiDAR only)

Frames are numbered from 0. Depth is registered to colour (same viewpoint, lower resolution),
so the depth intrinsics are the colour intrinsics scaled to dw x dh.
"""

from __future__ import annotations

import json
import re
import zipfile
import zlib
from collections.abc import Iterable
from contextlib import closing
from pathlib import Path
from typing import Any

import lzfse
import numpy as np

from .. import artefacts
from ..errors import InputError
from ..parallel import read_ahead
from ..progress import progress
from .camera import Intrinsics
from .folder import MANIFEST, CaptureWriter

NAME = "record3d"

METADATA = "metadata"
_MEMBER = re.compile(r"^rgbd/(\d+)\.(jpg|depth|conf)$")
_DEPTH_DTYPE = np.dtype("<f4")
_CONF_DTYPE = np.dtype("u1")

# metadata "cameraType": 1 = TrueDepth (selfie) camera, 0 = LiDAR (back) camera. This is the
# project's belief, not checked against a published specification; other values -> "unknown".
CAMERA_TYPES = {1: "truedepth", 0: "lidar"}

# A TrueDepth frame stored in the sensor's landscape orientation (w > h) shows a selfie lying on
# its side: turning it 90 degrees clockwise (camera.rotate_image(img, 90)) makes the head
# upright. Frames stored portrait (h > w; older Record3D versions) are taken as already upright,
# as are LiDAR frames. --rotate overrides this default. Not checked against a real landscape
# TrueDepth recording: if heads come out upside down there, the direction is 270.
FRONT_LANDSCAPE_ROTATION = 90


# --- detection ------------------------------------------------------------------------------

def detect(paths: list[Path]) -> bool:
    """One ``.r3d`` file, or a ZIP whose members include ``metadata`` and ``rgbd/``."""
    if len(paths) != 1 or not paths[0].is_file():
        return False
    p = paths[0]
    if p.suffix.lower() == ".r3d":
        return True  # even when corrupt, so that convert() says what is wrong with it
    try:
        with zipfile.ZipFile(p) as zf:
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    return METADATA in names and any(n.startswith("rgbd/") for n in names)


# --- conversion -----------------------------------------------------------------------------

def convert(paths: list[Path], out: Path, rotation_to_upright: int | None) -> Path:
    """Stream the frames of one ``.r3d`` into the capture folder ``out``; returns the manifest."""
    path = paths[0]
    with _open_zip(path) as zf:
        meta = _read_metadata(zf, path)
        color_K = _color_intrinsics(meta, path)
        depth_size = (_positive_int(meta, "dw", path), _positive_int(meta, "dh", path))
        indices, has_conf = _frame_indices(zf, path)
        times = _timestamps(meta, indices, path)
        camera = CAMERA_TYPES.get(meta.get("cameraType"), "unknown")
        rotation = default_rotation(camera, color_K) if rotation_to_upright is None else rotation_to_upright
        source = {"kind": NAME, "path": str(path), "camera": camera}
        with CaptureWriter(out, source=source, mode="video") as w:
            w.set_cameras(color_K, color_K.scaled(*depth_size), rotation_to_upright=rotation)
            # the archive is read by the read-ahead thread only, the folder written by this one
            with closing(read_ahead(lambda n: _read_frame(zf, path, n, depth_size, n in has_conf), indices)) as frames:
                for n, t, (color, depth, conf) in progress(zip(indices, times, frames), desc="ingesting frames",
                                                           total=len(indices)):
                    w.add_frame(color, depth, t, source=f"{path}:rgbd/{n}.jpg", confidence=conf)
            w.finish()
    return out / MANIFEST


def default_rotation(camera: str, color: Intrinsics) -> int:
    """Degrees clockwise that turn stored frames upright when the user gives no --rotate."""
    if camera == "truedepth" and color.width > color.height:
        return FRONT_LANDSCAPE_ROTATION
    return 0


def _open_zip(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputError(path, "not a ZIP archive (truncated or corrupt archive)") from None
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror or e})") from None


def _read_member(zf: zipfile.ZipFile, path: Path, name: str) -> bytes:
    """Bytes of one archive member; InputError naming ``path:name`` when it is damaged."""
    try:
        return zf.read(name)
    except KeyError:
        raise InputError(f"{path}:{name}", "member missing from the archive") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, OSError) as e:
        raise InputError(f"{path}:{name}", f"truncated or corrupt archive member ({e})") from None


def _read_metadata(zf: zipfile.ZipFile, path: Path) -> dict[str, Any]:
    if METADATA not in zf.namelist():
        raise InputError(path, "metadata missing (no 'metadata' member; not a Record3D export?)")
    raw = _read_member(zf, path, METADATA)
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}:{METADATA}", f"not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}:{METADATA}", "expected a JSON object")
    missing = [k for k in ("w", "h", "dw", "dh") if k not in meta]
    if missing:
        raise InputError(f"{path}:{METADATA}", f"metadata missing keys: {', '.join(missing)}")
    return meta


def _positive_int(meta: dict[str, Any], key: str, path: Path) -> int:
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v <= 0:
        raise InputError(f"{path}:{METADATA}", f"'{key}' must be a positive integer, got {v!r}")
    return int(v)


def _color_intrinsics(meta: dict[str, Any], path: Path) -> Intrinsics:
    """Colour intrinsics from the column-major ``K`` and the colour size ``w`` x ``h``."""
    where = f"{path}:{METADATA}"
    K = meta.get("K")
    if K is None:
        raise InputError(where, "intrinsics missing (no 'K' in metadata)")
    try:
        k = np.asarray(K, dtype=np.float64).reshape(3, 3, order="F")
    except (TypeError, ValueError):
        raise InputError(where, f"'K' must be 9 numbers (3x3 column-major), got {K!r}") from None
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(where, f"'K' has no positive focal lengths: {K!r}")
    if k[2, 0] or k[2, 1] or k[2, 2] != 1:
        raise InputError(where, "'K' is not a camera matrix stored column-major (last row must be 0 0 1)")
    return Intrinsics(_positive_int(meta, "w", path), _positive_int(meta, "h", path),
                      float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


def _frame_indices(zf: zipfile.ZipFile, path: Path) -> tuple[list[int], set[int]]:
    """Frame numbers with both colour and depth (sorted numerically), and those with confidence."""
    kinds: dict[str, set[int]] = {"jpg": set(), "depth": set(), "conf": set()}
    for name in zf.namelist():
        m = _MEMBER.match(name)
        if m:
            kinds[m.group(2)].add(int(m.group(1)))
    color, depth = kinds["jpg"], kinds["depth"]
    if not color and not depth:
        raise InputError(path, "no frames found (no rgbd/N.jpg and rgbd/N.depth members)")
    if color != depth:
        lone = [f"rgbd/{n}.jpg" for n in sorted(color - depth)] + [f"rgbd/{n}.depth" for n in sorted(depth - color)]
        shown = ", ".join(lone[:5]) + (" ..." if len(lone) > 5 else "")
        counts = (f"depth and colour counts disagree: {len(color)} colour, {len(depth)} depth; "
                  if len(color) != len(depth) else "")
        raise InputError(path, f"missing frames: {counts}unpaired {shown}")
    return sorted(color), kinds["conf"]


def _timestamps(meta: dict[str, Any], indices: list[int], path: Path) -> list[float]:
    """Seconds from the first frame: ``frameTimestamps`` when it covers every frame, else N / fps."""
    ts = meta.get("frameTimestamps")
    if isinstance(ts, list) and len(ts) > indices[-1] and all(isinstance(t, (int, float)) for t in ts):
        return [float(ts[n]) - float(ts[indices[0]]) for n in indices]
    fps = meta.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise InputError(f"{path}:{METADATA}", f"metadata missing keys: no usable 'fps' ({fps!r}) "
                                               "and no 'frameTimestamps' for every frame")
    return [(n - indices[0]) / float(fps) for n in indices]


def _read_frame(zf: zipfile.ZipFile, path: Path, n: int, depth_size: tuple[int, int],
                has_conf: bool) -> tuple[bytes, np.ndarray, np.ndarray | None]:
    """JPEG bytes, depth (dh, dw) float32 metres and confidence (dh, dw) uint8 or None."""
    color = _read_member(zf, path, f"rgbd/{n}.jpg")
    shape = (depth_size[1], depth_size[0])
    depth = _decode_plane(_read_member(zf, path, f"rgbd/{n}.depth"), f"{path}:rgbd/{n}.depth", shape, _DEPTH_DTYPE)
    conf = None
    if has_conf:
        conf = _decode_plane(_read_member(zf, path, f"rgbd/{n}.conf"), f"{path}:rgbd/{n}.conf", shape, _CONF_DTYPE)
    return color, depth.astype(np.float32), conf


def _decode_plane(blob: bytes, where: str, shape: tuple[int, int], dtype: np.dtype) -> np.ndarray:
    """Decompress one LZFSE plane into an array of ``shape`` (rows, cols)."""
    try:
        raw = lzfse.decompress(blob)
    except lzfse.error:
        raise InputError(where, "corrupt LZFSE stream (cannot be decompressed)") from None
    expected = shape[0] * shape[1] * dtype.itemsize
    if len(raw) != expected:
        raise InputError(where, f"LZFSE stream has the wrong size: {len(raw)} bytes, expected {expected} "
                                f"({shape[1]}x{shape[0]} {dtype.name}; are dw/dh in metadata right?)")
    return np.frombuffer(raw, dtype).reshape(shape)


# --- writing (tests, the capture simulator) -------------------------------------------------

def write_r3d(path: str | Path, frames: Iterable[tuple], K: np.ndarray | Intrinsics, fps: float,
              camera_type: int, timestamps: list[float] | None = None,
              poses: list[list[float]] | None = None, jpeg_quality: int = 95) -> Path:
    """Write a Record3D-style ``.r3d`` that :func:`convert` reads, atomically.

    ``frames`` yields ``(color, depth)`` or ``(color, depth, confidence)``, streamed one at a
    time: ``color`` RGB uint8 (h, w, 3) (encoded as JPEG) or JPEG bytes (kept), ``depth``
    (dh, dw) float metres (NaN or 0 = none), ``confidence`` (dh, dw) uint8. ``K`` is the usual
    row-major 3x3 camera matrix of the colour image (stored column-major, as Record3D does) or
    an Intrinsics. ``camera_type``: 1 TrueDepth, 0 LiDAR. ``poses``: per-frame
    ``[qx, qy, qz, qw, tx, ty, tz]`` (identity when omitted); ``timestamps`` in seconds.
    """
    path = Path(path)
    k = K.matrix if isinstance(K, Intrinsics) else np.asarray(K, np.float64).reshape(3, 3)
    sizes: dict[str, int] = {}
    n = 0
    with artefacts.atomic_file(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
        for n, frame in enumerate(frames):
            color, depth = frame[0], np.asarray(frame[1], _DEPTH_DTYPE)
            jpeg = color if isinstance(color, (bytes, bytearray)) else _encode_jpeg(color, jpeg_quality)
            h, w = artefacts.decode_image(bytes(jpeg), f"frame {n}").shape[:2]
            _check_size(sizes, n, w=w, h=h, dw=depth.shape[1], dh=depth.shape[0])
            zf.writestr(_entry(f"rgbd/{n}.jpg"), bytes(jpeg))
            zf.writestr(_entry(f"rgbd/{n}.depth"), lzfse.compress(depth.tobytes()))
            if len(frame) > 2 and frame[2] is not None:
                zf.writestr(_entry(f"rgbd/{n}.conf"), lzfse.compress(np.asarray(frame[2], _CONF_DTYPE).tobytes()))
        count = n + 1 if sizes else 0
        identity = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        meta: dict[str, Any] = {**sizes, "K": [float(x) for x in k.ravel(order="F")], "fps": fps,
                                "cameraType": int(camera_type), "initPose": identity,
                                "poses": poses if poses is not None else [identity] * count}
        if timestamps is not None:
            meta["frameTimestamps"] = [float(t) for t in timestamps]
        zf.writestr(_entry(METADATA), json.dumps(meta), compress_type=zipfile.ZIP_DEFLATED)
    return path


def _entry(name: str) -> zipfile.ZipInfo:
    """A zip entry dated 1980-01-01 (zip's epoch) rather than now, so reruns give the same bytes."""
    info = zipfile.ZipInfo(name)
    info.external_attr = 0o600 << 16
    return info


def _encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2          # the writer's (tests, the simulator); reading an .r3d needs no OpenCV

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"cannot encode a JPEG from an array of shape {rgb.shape}")
    return buf.tobytes()


def _check_size(sizes: dict[str, int], n: int, **now: int) -> None:
    """Remember the first frame's sizes; every later frame must match them."""
    if not sizes:
        sizes.update(now)
    elif sizes != now:
        raise ValueError(f"frame {n} has sizes {now}, frame 0 had {sizes}")
