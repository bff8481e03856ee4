"""The canonical capture folder that every stage after ingest reads.

Layout (schema: ``data_schema/capture.v1.schema.json``)::

    CAPTURE/
      capture.json          manifest: intrinsics, depth units, orientation, frames
      color/000000.jpg      colour at native resolution (JPEG bytes kept as captured, else PNG)
      depth/000000.exr      float32 depth in metres along the optical axis, 0 = no depth
      confidence/000000.png optional uint8 per-pixel depth confidence (sensor's own scale)

Frames are stored as the sensor delivered them; ``rotation_to_upright`` says how many degrees
clockwise to turn them so the head is upright (``camera.rotate_image`` and
``Intrinsics.rotated`` do that consistently). Depth and colour share a viewpoint unless the
manifest gives a depth-to-colour transform, so a depth pixel maps to colour by back-projecting
with the depth intrinsics and projecting with the colour intrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import artefacts
from ..errors import InputError
from .camera import Intrinsics

FORMAT = "hifihead.capture/1"
MANIFEST = "capture.json"

# Face captures happen at arm's length; a median depth outside this range means wrong units.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 10.0)


@dataclass(frozen=True)
class Frame:
    """One frame of a capture as listed in the manifest (paths relative to the folder)."""

    index: int
    timestamp: float
    color: str
    depth: str
    confidence: str | None = None
    source: str | None = None


class CaptureWriter:
    """Builds a capture folder in a temporary location; ``finish()`` checks it and renames.

    Use as a context manager: leaving the block without ``finish()`` (or with an exception)
    discards everything, so no partial capture is ever left behind::

        with CaptureWriter(out, source={...}, mode="video") as w:
            w.set_cameras(color_K, depth_K, rotation_to_upright=90)
            for ...: w.add_frame(color_jpeg_bytes, depth_m, timestamp)
            w.finish()
    """

    def __init__(self, out: str | Path, source: dict[str, Any], mode: str):
        self.out = Path(out)
        self.source = source
        self.mode = mode
        self._frames: list[dict[str, Any]] = []
        self._color: Intrinsics | None = None
        self._depth: Intrinsics | None = None
        self._rotation = 0
        self._depth_to_color: list[float] | None = None
        self._medians: list[float] = []
        self._ctx = None
        self._tmp: Path | None = None
        self._finished = False

    def __enter__(self) -> "CaptureWriter":
        self._ctx = artefacts.atomic_dir(self.out)
        self._tmp = self._ctx.__enter__()
        for sub in ("color", "depth"):
            (self._tmp / sub).mkdir()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None and not self._finished:
            # discard the folder, then raise: the context manager alone would swallow this error
            err = RuntimeError("CaptureWriter closed without finish()")
            self._ctx.__exit__(RuntimeError, err, None)
            raise err
        return self._ctx.__exit__(exc_type, exc, tb)

    def set_cameras(self, color: Intrinsics, depth: Intrinsics, rotation_to_upright: int = 0,
                    depth_to_color: np.ndarray | None = None) -> None:
        """Default intrinsics for all frames; ``depth_to_color`` is a 4x4 rigid transform (m)."""
        if rotation_to_upright % 90:
            raise ValueError("rotation_to_upright must be a multiple of 90")
        self._color, self._depth, self._rotation = color, depth, rotation_to_upright % 360
        if depth_to_color is not None:
            self._depth_to_color = [float(x) for x in np.asarray(depth_to_color, float).reshape(16)]

    def add_frame(self, color: bytes | np.ndarray, depth_m: np.ndarray, timestamp: float,
                  source: str | None = None, confidence: np.ndarray | None = None,
                  color_intrinsics: Intrinsics | None = None,
                  depth_intrinsics: Intrinsics | None = None) -> None:
        """Add a frame. ``color``: encoded JPEG bytes (kept as is) or an RGB uint8 array (PNG).

        ``depth_m``: (H, W) depth in metres, 0 or non-finite where there is none.
        ``source`` names the input file the frame came from, for error messages.
        """
        assert self._tmp is not None, "use CaptureWriter as a context manager"
        if self._color is None:
            raise RuntimeError("set_cameras() before add_frame()")
        i = len(self._frames)
        name = f"{i:06d}"
        where = source or f"frame {i}"
        cK = color_intrinsics or self._color
        dK = depth_intrinsics or self._depth
        if isinstance(color, (bytes, bytearray)):
            rel_color = f"color/{name}.jpg"
            # the header's size: select-frames decodes every frame's pixels, ingest need not
            shape = artefacts.encoded_image_size(bytes(color), where)
            artefacts.write_bytes(self._tmp / rel_color, bytes(color), atomic=False)   # the folder is atomic
        else:
            rel_color = f"color/{name}.png"
            shape = color.shape
            artefacts.write_image(self._tmp / rel_color, color)
        if (shape[1], shape[0]) != (cK.width, cK.height):
            raise InputError(where, f"colour is {shape[1]}x{shape[0]} but the intrinsics say {cK.width}x{cK.height}")
        depth = np.asarray(depth_m, np.float32)
        if depth.ndim != 2 or depth.shape != (dK.height, dK.width):
            raise InputError(where, f"depth has shape {depth.shape}, expected ({dK.height}, {dK.width})")
        valid = (depth > 0) & (depth < np.inf)             # NaN fails both tests
        depth = np.where(valid, depth, np.float32(0))
        # the median of every 4th row and column: the manifest's typical depth and the units
        # check need no more (the whole frame's took 1.6 ms of ingest's ~7 per frame)
        grid = valid[::4, ::4]
        if grid.any():
            self._medians.append(float(np.median(depth[::4, ::4][grid])))
        elif valid.any():                                  # a few valid pixels, none on the grid
            self._medians.append(float(np.median(depth[valid])))
        rel_depth = f"depth/{name}.exr"
        # RLE, not ZIP: the same pixels at a fraction of the CPU to write (2.2x less when
        # OpenImageIO wrote them; the zeros of a phone's depth compress as well; files ~1.5x
        # ZIP's size) and faster to read
        artefacts.write_exr(self._tmp / rel_depth, depth, compression="rle", atomic=False)
        entry: dict[str, Any] = {"index": i, "timestamp": float(timestamp), "color": rel_color,
                                 "depth": rel_depth, "depth_valid_fraction": round(float(valid.mean()), 4)}
        if confidence is not None:
            rel_conf = f"confidence/{name}.png"
            artefacts.write_image(self._tmp / rel_conf, np.asarray(confidence, np.uint8))
            entry["confidence"] = rel_conf
        if source is not None:
            entry["source"] = source
        if color_intrinsics is not None:
            entry["color_intrinsics"] = color_intrinsics.to_json()
        if depth_intrinsics is not None:
            entry["depth_intrinsics"] = depth_intrinsics.to_json()
        self._frames.append(entry)

    def finish(self) -> Path:
        """Check the whole capture, write the manifest and move the folder into place."""
        src = self.source.get("path")
        if not self._frames:
            raise InputError(src, "no frames found")
        if not self._medians:
            raise InputError(src, f"depth is invalid (zero, negative or NaN) in all {len(self._frames)} frames")
        median = float(np.median(self._medians))
        lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
        if median > hi:
            raise InputError(src, f"median depth is {median:g} m, implausible for a face capture "
                                  f"(millimetres declared as metres?)")
        if median < lo:
            raise InputError(src, f"median depth is {median:g} m, implausible for a face capture "
                                  f"(metres declared as millimetres, or wrong depth scale?)")
        depth_info: dict[str, Any] = {
            "intrinsics": self._depth.to_json(), "units": "m", "encoding": "exr-float32",
            "invalid_value": 0, "median_m": round(median, 4),
            "registration": {"kind": "depth_to_color", "depth_to_color": self._depth_to_color}
            if self._depth_to_color else {"kind": "same_viewpoint"},
        }
        manifest = {
            "source": self.source, "mode": self.mode, "units": "m", "camera_convention": "opencv",
            "rotation_to_upright": self._rotation,
            "color": {"intrinsics": self._color.to_json()}, "depth": depth_info,
            "frames": self._frames,
        }
        artefacts.write_json(self._tmp / MANIFEST, manifest, FORMAT)
        self._finished = True
        return self.out


class Capture:
    """Read access to a canonical capture folder."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / MANIFEST).is_file():
            raise InputError(self.root, f"not a capture folder (no {MANIFEST}); run 'hifihead ingest' first")
        self.manifest = artefacts.read_json(self.root / MANIFEST, FORMAT)
        self.frames = [Frame(**{k: f.get(k) for k in Frame.__dataclass_fields__}) for f in self.manifest["frames"]]
        self.rotation_to_upright: int = self.manifest["rotation_to_upright"]

    def __len__(self) -> int:
        return len(self.frames)

    def color_intrinsics(self, i: int) -> Intrinsics:
        f = self.manifest["frames"][i]
        return Intrinsics.from_json(f.get("color_intrinsics") or self.manifest["color"]["intrinsics"])

    def depth_intrinsics(self, i: int) -> Intrinsics:
        f = self.manifest["frames"][i]
        return Intrinsics.from_json(f.get("depth_intrinsics") or self.manifest["depth"]["intrinsics"])

    def color(self, i: int) -> np.ndarray:
        """RGB uint8 (H, W, 3) as stored."""
        return artefacts.read_image(self.root / self.frames[i].color)

    def depth(self, i: int, rows: tuple[int, int] | None = None) -> np.ndarray:
        """Depth in metres (H, W) float32 as stored, 0 where invalid; with ``rows`` (r0, r1)
        only those stored rows are read, the others are 0."""
        return artefacts.read_exr(self.root / self.frames[i].depth, rows)
