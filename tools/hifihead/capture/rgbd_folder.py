"""A plain RGB-D folder: colour images, depth images and an ``intrinsics.json``.

Layout::

    FOLDER/
      intrinsics.json     camera description (schema data_schema/rgbd-intrinsics.v1.schema.json)
      color/*.png|*.jpg   colour (or these directly in FOLDER)
      depth/*.png|*.exr   depth: 16-bit single-channel PNG or single-channel float EXR

Colour and depth are paired by sorted file name (numbers in names sort numerically, so
``2.png`` comes before ``10.png``). Depth in metres is the stored value times ``depth_scale_m``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..progress import progress
from .camera import Intrinsics
from .folder import MANIFEST, CaptureWriter

NAME = "rgbd-folder"
FORMAT = "hifihead.rgbd-intrinsics/1"
INTRINSICS = "intrinsics.json"

_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
_DEPTH_SUFFIXES = (".png", ".exr")
_JPEG_SUFFIXES = (".jpg", ".jpeg")
# a 4x4 depth_to_color must be rigid to this tolerance (rotation orthonormal, last row 0 0 0 1)
_RIGID_TOL = 1e-4


# --- detection ------------------------------------------------------------------------------

def detect(paths: list[Path]) -> bool:
    """One folder with an intrinsics.json or a depth/ subfolder."""
    if len(paths) != 1 or not paths[0].is_dir():
        return False
    return (paths[0] / INTRINSICS).is_file() or (paths[0] / "depth").is_dir()


# --- conversion -----------------------------------------------------------------------------

def convert(paths: list[Path], out: Path, rotation_to_upright: int | None) -> Path:
    """Stream the folder's frame pairs into the capture folder ``out``; returns the manifest."""
    folder = paths[0]
    spec = read_intrinsics(folder)
    color_K = Intrinsics.from_json(spec["color"])
    pairs = _pairs(folder)
    times = _timestamps(spec, len(pairs), folder / INTRINSICS)
    depth_to_color = _depth_to_color(spec, folder / INTRINSICS)
    rotation = spec.get("rotation_to_upright", 0) if rotation_to_upright is None else rotation_to_upright
    video = "fps" in spec or "timestamps" in spec
    source = {"kind": NAME, "path": str(folder), "camera": spec.get("camera", "unknown")}
    with CaptureWriter(out, source=source, mode="video" if video else "stills") as w:
        for i, (cpath, dpath) in progress(enumerate(pairs), desc="ingesting frames", total=len(pairs)):
            depth = read_depth(dpath, spec["depth_scale_m"])
            if i == 0:
                depth_K = _depth_intrinsics(spec, color_K, depth.shape)
                w.set_cameras(color_K, depth_K, rotation, depth_to_color)
            if depth.shape != (depth_K.height, depth_K.width):
                raise InputError(dpath, f"depth is {depth.shape[1]}x{depth.shape[0]}, expected "
                                        f"{depth_K.width}x{depth_K.height} (the depth intrinsics' size)")
            w.add_frame(read_color(cpath), depth, times[i], source=str(cpath))
        w.finish()
    return out / MANIFEST


def read_intrinsics(folder: Path) -> dict[str, Any]:
    """The folder's intrinsics.json, checked against its schema."""
    path = folder / INTRINSICS
    if not path.is_file():
        raise InputError(path, f"intrinsics missing (an RGB-D folder needs {INTRINSICS}, "
                               f"format {FORMAT!r}; see data_schema/rgbd-intrinsics.v1.schema.json)")
    return artefacts.read_json(path, FORMAT)


def _natural_key(p: Path) -> tuple:
    """Sort key that orders digit runs by value: frame2 < frame10."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", p.name))


def _files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Image files in ``folder`` with one of ``suffixes``, hidden files skipped, in natural order."""
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir()
                   if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in suffixes), key=_natural_key)


def _pairs(folder: Path) -> list[tuple[Path, Path]]:
    """(colour, depth) file pairs in sorted order; colour from color/ if present, else the top level."""
    color_dir = folder / "color" if (folder / "color").is_dir() else folder
    colors, depths = _files(color_dir, _COLOR_SUFFIXES), _files(folder / "depth", _DEPTH_SUFFIXES)
    if not depths:
        raise InputError(folder / "depth", "no depth images found (depth/*.png or depth/*.exr)")
    if len(colors) != len(depths):
        raise InputError(folder, f"depth and colour counts disagree: {len(colors)} colour "
                                 f"(in {color_dir.name}/), {len(depths)} depth (in depth/)")
    return list(zip(colors, depths))


def _timestamps(spec: dict[str, Any], n: int, where: Path) -> list[float]:
    """Seconds from the first frame: ``timestamps``, else index / ``fps``, else the index (stills)."""
    if "timestamps" in spec:
        ts = spec["timestamps"]
        if len(ts) != n:
            raise InputError(where, f"has {len(ts)} timestamps for {n} frames")
        return [float(t) - float(ts[0]) for t in ts]
    fps = float(spec.get("fps", 1.0))
    return [i / fps for i in range(n)]


def _depth_intrinsics(spec: dict[str, Any], color: Intrinsics, shape: tuple[int, ...]) -> Intrinsics:
    """The given depth intrinsics, else the colour ones scaled to the first depth image (H, W)."""
    if "depth" in spec:
        return Intrinsics.from_json(spec["depth"])
    return color.scaled(shape[1], shape[0])


def _depth_to_color(spec: dict[str, Any], where: Path) -> np.ndarray | None:
    """The 4x4 depth-to-colour transform, checked to be rigid, or None (same viewpoint)."""
    if "depth_to_color" not in spec:
        return None
    T = np.asarray(spec["depth_to_color"], np.float64).reshape(4, 4)
    R = T[:3, :3]
    rigid = (np.allclose(T[3], [0, 0, 0, 1], atol=_RIGID_TOL) and np.allclose(R.T @ R, np.eye(3), atol=_RIGID_TOL)
             and np.linalg.det(R) > 0)
    if not rigid:
        raise InputError(where, "depth_to_color is not a rigid transform (4x4 row-major, rotation and "
                                "translation in metres, last row 0 0 0 1)")
    return T


def read_color(path: Path) -> bytes | np.ndarray:
    """JPEG bytes as captured, or an RGB uint8 (H, W, 3) array decoded from a PNG."""
    if path.suffix.lower() in _JPEG_SUFFIXES:
        try:
            return path.read_bytes()
        except OSError as e:
            raise InputError(path, f"cannot be read ({e.strerror or e})") from None
    img = artefacts.read_image(path)
    if img.dtype != np.uint8:
        raise InputError(path, f"colour PNG must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3])  # drops alpha


def read_depth(path: Path, scale_m: float) -> np.ndarray:
    """Depth (H, W) float32 metres: a 16-bit PNG or one-channel EXR, times ``scale_m``; 0 = none."""
    if path.suffix.lower() == ".exr":
        data = artefacts.read_exr(path)
        if data.ndim != 2:
            raise InputError(path, f"depth EXR must have one channel, got {data.shape[2]}")
    else:
        data = artefacts.read_image(path)
        if data.dtype != np.uint16 or data.ndim != 2:
            channels = 1 if data.ndim == 2 else data.shape[2]
            raise InputError(path, f"depth PNG must be 16-bit single-channel, got {data.dtype} "
                                   f"with {channels} channel(s)")
    return (data.astype(np.float64) * scale_m).astype(np.float32)

