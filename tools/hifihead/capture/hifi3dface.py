"""The hifi3dface reference implementation's RGB-D capture folder (github.com/tencent-ailab/hifi3dface).

Layout (its ``data_prepare/run_data_preparation.py``, RGB-D mode): one folder of ``*.jpg``
colour and ``*.png`` depth frames, paired by sorted file name; frames are 480x640 portrait, or
640x480 landscape, which that code transposes to portrait before use. Intrinsics are hard-coded
for the portrait frame (``optimization/rgbd/step0_prepare_frontend_data.py``) and colour is
registered to depth at the same size.

Landscape frames are stored here as they are, not transposed. A transpose is a rotation plus a
mirror (transpose(A) = fliplr(rot90_cw(A))), so the portrait intrinsics applied to the
transposed pixels describe a mirrored camera. The landscape pixels themselves are an ordinary
camera whose intrinsics are the portrait ones with x and y swapped (fx<->fy, cx<->cy): the
point (X, Y, Z) there is (Y, X, Z) in the reference code's portrait frame. Turning the landscape
frame 90 degrees clockwise gives the reference's upright portrait view, mirrored left-right,
hence rotation_to_upright = 90 for landscape folders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import artefacts
from ..errors import InputError
from ..progress import progress
from .camera import Intrinsics
from .folder import MANIFEST, CaptureWriter

NAME = "hifi3dface-folder"

# The reference code's camera, for a 480 wide x 640 high portrait frame.
PORTRAIT_INTRINSICS = Intrinsics(480, 640, fx=592.7247, fy=593.7484, cx=239.7348, cy=319.4659)
LANDSCAPE_INTRINSICS = Intrinsics(640, 480, fx=PORTRAIT_INTRINSICS.fy, fy=PORTRAIT_INTRINSICS.fx,
                                  cx=PORTRAIT_INTRINSICS.cy, cy=PORTRAIT_INTRINSICS.cx)

# Depth PNG encoding, as decoded by the reference code (optimization/rgbd/RGBD_utils/preProcess.py,
# preProcess.load_one_PNG_depth): img = cv2.imread(png) (BGR); depth_mm = (img[..., 2] * 255 +
# img[..., 1]) / 10, blue unused. So red is the high byte, green the low byte, the multiplier is
# 255 (not 256) and the unit a tenth of a millimetre. Read from its source, not run against data.
DEPTH_HIGH_LOW_CHANNELS = (0, 1)  # (high, low) channel indices in RGB order: red, green
DEPTH_HIGH_MULTIPLIER = 255
DEPTH_UNIT_M = 1e-4

# degrees clockwise from a stored landscape frame to the reference's upright view (see above)
LANDSCAPE_ROTATION = 90

# The layout carries no timing; the paper's iPhone X capture took 200-300 frames in under
# 10 seconds, so timestamps assume 30 frames per second.
ASSUMED_FPS = 30.0

_COLOR_SUFFIXES = (".jpg",)  # the reference globs *.jpg and *.JPG
_DEPTH_SUFFIXES = (".png",)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --- detection ------------------------------------------------------------------------------

def detect(paths: list[Path]) -> bool:
    """One folder of .jpg and about as many 8-bit RGB .png, without intrinsics.json or depth/."""
    if len(paths) != 1 or not paths[0].is_dir():
        return False
    folder = paths[0]
    if (folder / "intrinsics.json").exists() or (folder / "depth").is_dir():
        return False  # an RGB-D folder (rgbd_folder.py)
    colors, depths = _listing(folder)
    if not colors or not depths or abs(len(colors) - len(depths)) > max(1, len(colors) // 5):
        return False
    return _png_header_fits(depths[0])


def _listing(folder: Path) -> tuple[list[Path], list[Path]]:
    """Colour and depth files, each sorted by name as the reference code pairs them.

    Hidden files (e.g. macOS ``._*``) are skipped, as the reference's glob skips them.
    """
    files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")),
                   key=lambda p: p.name)
    return ([p for p in files if p.suffix.lower() in _COLOR_SUFFIXES],
            [p for p in files if p.suffix.lower() in _DEPTH_SUFFIXES])


def _png_header_fits(path: Path) -> bool:
    """False only when the PNG header says it is not 8-bit RGB(A), e.g. a 16-bit depth PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return True
    if len(head) < 26 or not head.startswith(_PNG_MAGIC):
        return True  # damaged: let convert() say so
    bit_depth, colour_type = head[24], head[25]
    return bit_depth == 8 and colour_type in (2, 6)


# --- conversion -----------------------------------------------------------------------------

def convert(paths: list[Path], out: Path, rotation_to_upright: int | None) -> Path:
    """Stream the folder's frame pairs into the capture folder ``out``; returns the manifest."""
    folder = paths[0]
    colors, depths = _listing(folder)
    if len(colors) != len(depths):
        raise InputError(folder, f"depth and colour counts disagree: {len(colors)} colour (*.jpg), "
                                 f"{len(depths)} depth (*.png)")
    if not colors:
        raise InputError(folder, "no frames found (no *.jpg colour with *.png depth)")
    source = {"kind": NAME, "path": str(folder), "camera": "unknown"}
    with CaptureWriter(out, source=source, mode="video") as w:
        K = None
        for i, (cpath, dpath) in progress(enumerate(zip(colors, depths)), desc="ingesting frames", total=len(colors)):
            jpeg, depth = _read_pair(cpath, dpath)
            frame_K = intrinsics_for(depth.shape, dpath)
            if K is None:
                K = frame_K
                rotation = LANDSCAPE_ROTATION if K == LANDSCAPE_INTRINSICS else 0
                w.set_cameras(K, K, rotation if rotation_to_upright is None else rotation_to_upright)
            elif frame_K != K:
                raise InputError(dpath, f"frames mix portrait and landscape ({colors[0].name} is "
                                        f"{K.width}x{K.height}, {cpath.name} is {frame_K.width}x{frame_K.height})")
            w.add_frame(jpeg, depth, i / ASSUMED_FPS, source=str(cpath))
        w.finish()
    return out / MANIFEST


def intrinsics_for(shape: tuple[int, ...], where: Path) -> Intrinsics:
    """The reference camera for a frame of ``shape`` (H, W): portrait (640, 480) or landscape (480, 640)."""
    for K in (PORTRAIT_INTRINSICS, LANDSCAPE_INTRINSICS):
        if tuple(shape[:2]) == (K.height, K.width):
            return K
    raise InputError(where, f"frame is {shape[1]}x{shape[0]}; the hifi3dface layout's hard-coded intrinsics "
                            "are for 480x640 (or 640x480) frames (use an RGB-D folder with intrinsics.json)")


def _read_pair(cpath: Path, dpath: Path) -> tuple[bytes, np.ndarray]:
    """JPEG bytes (kept as captured) and depth (H, W) float32 metres; their sizes must agree."""
    try:
        jpeg = cpath.read_bytes()
    except OSError as e:
        raise InputError(cpath, f"cannot be read ({e.strerror or e})") from None
    ch, cw = artefacts.encoded_image_size(jpeg, cpath)    # the writer decodes it fully
    depth = decode_depth_png(artefacts.read_image(dpath), dpath)
    if depth.shape != (ch, cw):
        raise InputError(dpath, f"depth is {depth.shape[1]}x{depth.shape[0]} but its colour image "
                                f"{cpath.name} is {cw}x{ch}")
    return jpeg, depth


def decode_depth_png(rgb: np.ndarray, where: Path) -> np.ndarray:
    """Depth (H, W) float32 metres from the reference's 8-bit RGB(A) depth PNG (H, W, 3|4); 0 = none."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise InputError(where, f"depth PNG must be 8-bit RGB (two channels encode depth), got "
                                f"{rgb.dtype} with shape {rgb.shape}")
    hi, lo = DEPTH_HIGH_LOW_CHANNELS
    units = rgb[..., hi].astype(np.float64) * DEPTH_HIGH_MULTIPLIER + rgb[..., lo]
    return (units * DEPTH_UNIT_M).astype(np.float32)


def encode_depth_png(depth_m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`decode_depth_png` (tests, simulator): (H, W) metres -> (H, W, 3) uint8 RGB."""
    units = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0) / DEPTH_UNIT_M), 0, 255 * DEPTH_HIGH_MULTIPLIER + 254)
    units = units.astype(np.int64)
    rgb = np.zeros((*units.shape, 3), np.uint8)
    hi, lo = DEPTH_HIGH_LOW_CHANNELS
    rgb[..., hi] = units // DEPTH_HIGH_MULTIPLIER
    rgb[..., lo] = units % DEPTH_HIGH_MULTIPLIER
    return rgb
