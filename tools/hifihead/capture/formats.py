"""Input-format detection and dispatch for ``hifihead ingest``.

Each reader module exposes ``NAME``, ``detect(paths) -> bool`` (cheap: looks at names and
magic bytes only) and ``convert(paths, out, rotation_to_upright) -> Path`` (writes the canonical
capture folder through ``folder.CaptureWriter`` and returns the manifest path).
``rotation_to_upright`` is None when the user did not override it.
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path

from ..errors import InputError

# format name -> reader module, in detection order; imported when asked for (the portrait
# reader alone loads pillow_heif and OpenCV: ~60 ms an .r3d's ingest need not pay)
MODULES = {"record3d": "record3d", "portrait": "portrait", "hifi3dface-folder": "hifi3dface",
           "rgbd-folder": "rgbd_folder"}
NAMES = tuple(MODULES)


def reader(name: str):
    """The reader module of format ``name`` (one of ``NAMES``)."""
    module = import_module(f".{MODULES[name]}", __package__)
    assert module.NAME == name, (module.NAME, name)
    return module


def detect(paths: list[Path]) -> str:
    """Name of the reader that recognises ``paths``; InputError naming the input otherwise."""
    for p in paths:
        if not p.exists():
            raise InputError(p, "no such file or folder")
    for name in NAMES:
        if reader(name).detect(paths):
            return name
    what = paths[0] if len(paths) == 1 else f"{paths[0]} (and {len(paths) - 1} more)"
    raise InputError(what, "unknown capture format (expected a Record3D .r3d, iPhone portrait photos "
                           "with depth, a hifi3dface folder, or an RGB-D folder with intrinsics.json)")


def ingest(paths: list[Path], out: Path, fmt: str = "auto", rotation_to_upright: int | None = None) -> Path:
    """Convert ``paths`` (format ``fmt`` or detected) into the capture folder ``out``."""
    paths = [Path(p) for p in paths]
    name = detect(paths) if fmt == "auto" else fmt
    return reader(name).convert(paths, Path(out), rotation_to_upright)
