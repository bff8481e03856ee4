"""Reader for iPhone Portrait-mode photos (HEIC or JPEG) with an embedded depth map.

What Apple stores (checked on front-camera shots from an iPhone 14 / iOS 16.0 HEIC and an
iPhone XS / iOS 16.1 JPEG):

- the colour photo, here 2316x3088 and already upright (EXIF orientation 1; HEIC ``irot`` 0);
- a 640x480-class auxiliary image with 8-bit disparity (1/m) or depth (m), linearly quantised
  between ``apdi:FloatMinValue`` and ``apdi:FloatMaxValue``. HEIC: an auxiliary image item
  (``urn:mpeg:hevc:2015:auxid:2``); JPEG: a secondary image in the MPF (CIPA DC-007) index;
- an XMP packet beside it with Apple's AVCameraCalibrationData (namespace ``depthData``):
  the intrinsic matrix at ``IntrinsicMatrixReference{Width,Height}``, lens distortion, accuracy.

Apple registers the depth map to the photo (same camera, same distortion), so depth and colour
share a viewpoint and the depth intrinsics are the colour intrinsics scaled to the depth size.
"""

from __future__ import annotations

import io
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pillow_heif
from PIL import Image

from ..errors import InputError
from .camera import Intrinsics, rotate_image
from .folder import MANIFEST, CaptureWriter

NAME = "portrait"

PHOTO_SUFFIXES = (".heic", ".heif", ".jpg", ".jpeg")
NO_DEPTH = "no embedded depth map: not a Portrait-mode photo?"

_RDF = "{http://www.w3.org/1999/02/22-rdf-syntax-ns#}"
_APDI = "{http://ns.apple.com/pixeldatainfo/1.0/}"
_DEPTH = "{http://ns.apple.com/depthData/1.0/}"
_DEPTH_XMP_NS = b"http://ns.apple.com/depthData/1.0/"
# Byte strings whose presence means "this file carries a depth map" (detect() looks for them).
_DEPTH_MARKERS = (_DEPTH_XMP_NS, b"urn:mpeg:hevc:2015:auxid:2", b"urn:mpeg:mpegB:cicp:systems:auxiliary:depth")
_XMP_PACKET = re.compile(rb"<x:xmpmeta.*?</x:xmpmeta>", re.S)
_EXIF_ROTATION = {1: 0, 3: 180, 6: 90, 8: 270}   # EXIF orientation -> degrees clockwise to upright
_EXIF_MIRRORED = (2, 4, 5, 7)
_SENSOR_35MM_DIAGONAL_MM = 43.2666                # diagonal of a 36x24 mm frame
_SQUARE_PIXEL_TOLERANCE = 0.02


@dataclass(frozen=True)
class _DepthMeta:
    """Apple's depth XMP: how to turn stored integers into metres, and the calibration."""

    kind: str                 # "disparity" (1/m) or "depth" (m)
    float_range: tuple[float, float]
    int_range: tuple[int, int]
    camera_matrix: np.ndarray  # (3, 3) K, Apple's convention (pixel-corner origin)
    reference_size: tuple[int, int]  # (width, height) that K refers to


@dataclass
class _Photo:
    """One photo, decoded, in its stored pixel grid."""

    path: Path
    color: bytes | np.ndarray  # JPEG bytes as stored, or RGB uint8 (H, W, 3)
    depth_m: np.ndarray        # float32 (h, w), 0 where invalid
    color_k: Intrinsics
    depth_k: Intrinsics
    rotation: int              # degrees clockwise that turn this photo upright
    camera: str


# --- reader interface -----------------------------------------------------------------------

def detect(paths: list[Path]) -> bool:
    """True when every path is a HEIC/JPEG photo (or a folder of them) with a depth map."""
    try:
        photos = _photo_paths(paths)
        return all(_has_depth_marker(p.read_bytes()) for p in photos)
    except (InputError, OSError):
        return False


def convert(paths: list[Path], out: Path, rotation_to_upright: int | None) -> Path:
    """Write one stills frame per photo into the capture folder ``out``; returns its manifest."""
    source = {"kind": "iphone-portrait", "path": str(paths[0]), "camera": "unknown"}
    cameras = set()
    with CaptureWriter(out, source=source, mode="stills") as w:
        first = None
        for i, photo in enumerate(_aligned_photos(_photo_paths(paths))):
            if first is None:
                first = photo
                w.set_cameras(photo.color_k, photo.depth_k,
                              photo.rotation if rotation_to_upright is None else rotation_to_upright)
            cameras.add(photo.camera)
            # Stills have no shared clock: photos from different sessions or phones (the test
            # set spans 4 days and two iPhones) would give EXIF times that run backwards.
            w.add_frame(photo.color, photo.depth_m, timestamp=float(i), source=photo.path.name,
                        color_intrinsics=photo.color_k if photo.color_k != first.color_k else None,
                        depth_intrinsics=photo.depth_k if photo.depth_k != first.depth_k else None)
        w.source["camera"] = cameras.pop() if len(cameras) == 1 else "mixed"
        return w.finish() / MANIFEST


# --- inputs ---------------------------------------------------------------------------------

def _photo_paths(paths: list[Path]) -> list[Path]:
    """The photo files named by ``paths``, in the order given; a folder gives its photos by name."""
    photos: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and not f.name.startswith(".")
                           and f.suffix.lower() in PHOTO_SUFFIXES)
            if not found:
                raise InputError(p, f"no photos ({', '.join(PHOTO_SUFFIXES)}) in this folder")
            photos += found
        elif p.suffix.lower() in PHOTO_SUFFIXES:
            photos.append(p)
        else:
            raise InputError(p, f"not a Portrait-mode photo (expected {', '.join(PHOTO_SUFFIXES)})")
    if not photos:
        raise InputError(None, "no photos given")
    return photos


def _has_depth_marker(data: bytes) -> bool:
    return (_is_heif(data) or _is_jpeg(data)) and any(m in data for m in _DEPTH_MARKERS)


def _is_heif(data: bytes) -> bool:
    return data[4:8] == b"ftyp"


def _is_jpeg(data: bytes) -> bool:
    return data[:3] == b"\xff\xd8\xff"


def _read_photo(path: Path) -> _Photo:
    """Decode one photo: colour, depth in metres, intrinsics, orientation and camera."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot be read ({e.strerror})") from None
    if _is_heif(data):
        color, depth_raw, xmp, exif = _read_heic(path, data)
        # HEIF's own transforms (irot/imir) are applied by libheif and are what defines the
        # image; EXIF orientation must then be ignored, so a decoded HEIC is upright.
        rotation = 0
    elif _is_jpeg(data):
        color, depth_raw, xmp, exif = _read_jpeg(path, data)
        rotation = _exif_rotation(path, exif)
    else:
        raise InputError(path, "neither a HEIC nor a JPEG file")
    width, height = _color_size(path, color)
    meta = _parse_depth_xmp(path, xmp)
    color_k = _color_intrinsics(path, meta, width, height, exif)
    depth_h, depth_w = depth_raw.shape
    if abs(depth_w * height - depth_h * width) > 0.01 * width * height:
        raise InputError(path, f"depth map is {depth_w}x{depth_h} but the photo is {width}x{height} "
                               f"(different aspect ratio)")
    return _Photo(path, color, _depth_metres(path, depth_raw, meta), color_k,
                  color_k.scaled(depth_w, depth_h), rotation, _camera_kind(exif))


def _aligned_photos(paths: list[Path]) -> Iterator[_Photo]:
    """Read the photos one by one, each turned to the first photo's orientation.

    The capture has one rotation_to_upright (the first photo's), so a photo stored in another
    orientation (e.g. a landscape-stored JPEG among upright ones) is rotated to match it.
    """
    common = None
    for path in paths:
        photo = _read_photo(path)
        common = photo.rotation if common is None else common
        yield _turned(photo, (photo.rotation - common) % 360)


def _turned(photo: _Photo, degrees_cw: int) -> _Photo:
    """The photo turned clockwise: colour (decoded to an array), depth and intrinsics."""
    if degrees_cw == 0:
        return photo
    color = photo.color
    if isinstance(color, bytes):
        color = _decode_jpeg(photo.path, color, cv2.IMREAD_COLOR_RGB)
    return _Photo(photo.path, rotate_image(color, degrees_cw), rotate_image(photo.depth_m, degrees_cw),
                  photo.color_k.rotated(degrees_cw), photo.depth_k.rotated(degrees_cw),
                  (photo.rotation - degrees_cw) % 360, photo.camera)


# --- HEIC -----------------------------------------------------------------------------------

def _read_heic(path: Path, data: bytes) -> tuple[np.ndarray, np.ndarray, bytes, bytes]:
    """(colour RGB uint8 (H, W, 3), raw depth (h, w), depth XMP packet, EXIF bytes)."""
    _check_heif_boxes(path, data)
    try:
        heif = pillow_heif.open_heif(io.BytesIO(data))
        depth_images = heif.info.get("depth_images") or []
        if not depth_images:
            raise InputError(path, NO_DEPTH)
        color = np.asarray(heif)
        depth_raw = np.asarray(depth_images[0])
    except (ValueError, RuntimeError, OSError) as e:
        raise InputError(path, f"corrupt HEIC ({_first_line(e)})") from None
    xmp = _depth_xmp_packet(data)
    if xmp is None:
        raise InputError(path, "depth map has no Apple depth metadata (XMP depthData): "
                               "cannot tell its scale or the camera intrinsics")
    return np.ascontiguousarray(color[..., :3]), depth_raw, xmp, heif.info.get("exif") or b""


def _check_heif_boxes(path: Path, data: bytes) -> None:
    """InputError when a top-level ISO-BMFF box runs past the end of the file.

    libheif decodes a grid image with missing tiles without complaint, so a truncated HEIC
    must be caught here rather than by the decoder.
    """
    pos = 0
    while pos < len(data):
        header = data[pos:pos + 16]
        if len(header) < 8 or header[:4] == b"\0\0\0\1" and len(header) < 16:
            raise InputError(path, f"truncated or corrupt HEIC (the box header at byte {pos} is cut off)")
        size, kind = struct.unpack(">I4s", header[:8])
        if size == 0:  # the box runs to the end of the file
            return
        if size == 1:  # a 64-bit size follows the type
            (size,) = struct.unpack(">Q", header[8:16])
        if size < 8 or pos + size > len(data):
            raise InputError(path, f"truncated or corrupt HEIC (box '{kind.decode('latin-1')}' needs "
                                   f"{pos + size} bytes, the file has {len(data)})")
        pos += size


# --- JPEG -----------------------------------------------------------------------------------

def _read_jpeg(path: Path, data: bytes) -> tuple[bytes, np.ndarray, bytes, bytes]:
    """(primary JPEG bytes as stored, raw depth (h, w) uint8, depth XMP packet, EXIF bytes)."""
    segments = _jpeg_segments(path, data)
    exif = next((p for m, _, p in segments if m == 0xE1 and p.startswith(b"Exif\0\0")), b"")
    mpf = next(((at, p) for m, at, p in segments if m == 0xE2 and p.startswith(b"MPF\0")), None)
    if mpf is None:
        raise InputError(path, NO_DEPTH)
    tiff_start = mpf[0] + 4  # MPF offsets count from its TIFF header, after 'MPF\0'
    secondary = sorted((tiff_start + off, tiff_start + off + size)
                       for off, size in _mpf_entries(path, mpf[1][4:]) if off > 0)
    if not secondary:
        raise InputError(path, NO_DEPTH)
    end = max(end for _, end in secondary)
    if end > len(data):
        raise InputError(path, f"truncated JPEG (an embedded image ends at byte {end}, the file has {len(data)})")
    for start, end in secondary:
        xmp = _depth_xmp_packet(data[start:end])
        if xmp is not None:
            depth_raw = _decode_jpeg(path, data[start:end], cv2.IMREAD_GRAYSCALE)
            break
    else:
        raise InputError(path, NO_DEPTH)
    # Apple writes a primary-image size in the MPF index that is ~12 kB short (iOS 16.1), so
    # the primary is taken as everything before the first embedded image.
    primary = data[:secondary[0][0]]
    _check_complete_jpeg(path, primary)
    return primary, depth_raw, xmp, exif


def _jpeg_segments(path: Path, data: bytes) -> list[tuple[int, int, bytes]]:
    """(marker, payload offset, payload) of the JPEG header segments at the start of ``data``, up to SOS."""
    segments: list[tuple[int, int, bytes]] = []
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xDA:  # start of scan: the header is over
            return segments
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        segments.append((marker, pos + 4, data[pos + 4:pos + 2 + length]))
        pos += 2 + length
    raise InputError(path, "truncated or corrupt JPEG header")


def _mpf_entries(path: Path, tiff: bytes) -> list[tuple[int, int]]:
    """(offset, size) of every image in an MPF index (``tiff``: the APP2 payload after 'MPF\\0')."""
    try:
        endian = {b"II": "<", b"MM": ">"}[tiff[:2]]
        (ifd,) = struct.unpack(endian + "I", tiff[4:8])
        (count,) = struct.unpack(endian + "H", tiff[ifd:ifd + 2])
        for i in range(count):
            tag, _, nbytes, value = struct.unpack(endian + "HHII", tiff[ifd + 2 + 12 * i:ifd + 14 + 12 * i])
            if tag == 0xB002:  # MPEntry: 16 bytes per image
                entries = [struct.unpack(endian + "IIIHH", tiff[value + 16 * k:value + 16 * k + 16])
                           for k in range(nbytes // 16)]
                return [(offset, size) for _, size, offset, _, _ in entries]
    except (KeyError, struct.error):
        pass
    raise InputError(path, "corrupt MPF (multi-picture) index")


def _check_complete_jpeg(path: Path, jpeg: bytes) -> None:
    # OpenCV decodes a truncated JPEG with only a warning, so check the end-of-image marker.
    if not (_is_jpeg(jpeg) and jpeg.rstrip(b"\0").endswith(b"\xff\xd9")):
        raise InputError(path, "truncated or corrupt JPEG (an image does not end with EOI)")


def _decode_jpeg(path: Path, jpeg: bytes, flags: int) -> np.ndarray:
    """Decode JPEG bytes: (H, W) for IMREAD_GRAYSCALE, RGB (H, W, 3) for IMREAD_COLOR_RGB."""
    _check_complete_jpeg(path, jpeg)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InputError(path, "corrupt JPEG (cannot be decoded)")
    return img


def _color_size(path: Path, color: bytes | np.ndarray) -> tuple[int, int]:
    """(width, height) of the colour image, from the JPEG frame header without decoding."""
    if isinstance(color, np.ndarray):
        return color.shape[1], color.shape[0]
    for marker, _, payload in _jpeg_segments(path, color):
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            height, width = struct.unpack(">HH", payload[1:5])
            return width, height
    raise InputError(path, "corrupt JPEG (no frame header)")


# --- Apple depth metadata -------------------------------------------------------------------

def _depth_xmp_packet(data: bytes) -> bytes | None:
    """The first XMP packet in ``data`` that carries Apple's depthData calibration."""
    return next((m.group() for m in _XMP_PACKET.finditer(data) if _DEPTH_XMP_NS in m.group()), None)


def _xmp_properties(path: Path, packet: bytes) -> dict[str, str | list[str]]:
    """Every property of every rdf:Description, as {'{namespace}name': text or [items]}."""
    if b"<!ENTITY" in packet:  # XMP never needs entities; refuse entity-expansion bombs
        raise InputError(path, "depth metadata (XMP) contains XML entities")
    try:
        root = ET.fromstring(packet)
    except ET.ParseError as e:
        raise InputError(path, f"corrupt depth metadata (XMP: {e})") from None
    props: dict[str, str | list[str]] = {}
    for desc in root.iter(f"{_RDF}Description"):
        props.update((k, v) for k, v in desc.attrib.items() if not k.startswith(_RDF))
        for el in desc:
            items = el.findall(f"./*/{_RDF}li")  # rdf:Seq / rdf:Bag / rdf:Alt
            props[el.tag] = [(li.text or "").strip() for li in items] if items else (el.text or "").strip()
    return props


def _parse_depth_xmp(path: Path, packet: bytes) -> _DepthMeta:
    """Read the fields this reader needs from Apple's depth XMP; InputError naming what lacks."""
    props = _xmp_properties(path, packet)

    def get(key: str, what: str) -> str | list[str]:
        if key not in props:
            raise InputError(path, f"depth metadata lacks {key.split('}')[1]} ({what})")
        return props[key]

    try:
        kind = str(get(_APDI + "AuxiliaryImageType", "disparity or depth"))
        if kind not in ("disparity", "depth"):
            raise InputError(path, f"auxiliary image is '{kind}', expected disparity or depth")
        accuracy = props.get(_DEPTH + "Accuracy", "absolute")
        if accuracy != "absolute":
            raise InputError(path, f"depth accuracy is '{accuracy}': the depth map is not metric")
        float_range = (float(get(_APDI + "FloatMinValue", "depth scale")),
                       float(get(_APDI + "FloatMaxValue", "depth scale")))
        int_range = (int(props.get(_APDI + "IntMinValue", 0)), int(props.get(_APDI + "IntMaxValue", 255)))
        matrix = get(_DEPTH + "IntrinsicMatrix", "camera intrinsics")
        reference = (int(get(_DEPTH + "IntrinsicMatrixReferenceWidth", "camera intrinsics")),
                     int(get(_DEPTH + "IntrinsicMatrixReferenceHeight", "camera intrinsics")))
        k = _camera_matrix(path, [float(v) for v in matrix])
    except (TypeError, ValueError):
        raise InputError(path, "corrupt depth metadata (a number cannot be read)") from None
    if int_range[1] <= int_range[0] or reference[0] <= 0 or reference[1] <= 0:
        raise InputError(path, "corrupt depth metadata (empty value range or reference size)")
    # Lens distortion is ignored (Intrinsics.distortion stays empty). Apple models it as a
    # radial lookup table: the magnification of the radius at evenly spaced radii from the
    # distortion centre to the farthest corner (AVCameraCalibrationData.lensDistortionLookupTable);
    # the XMP holds 8 polynomial coefficients for that curve, odd powers included, in a
    # normalisation Apple does not document, so it maps onto OpenCV's k1..k3 (even powers of
    # r/f) neither exactly nor reliably. The depth map is distorted like the photo (Apple aligns
    # them), so the two stay registered. The iPhone 14 writes zeros; the iPhone XS does not.
    return _DepthMeta(kind, float_range, int_range, k, reference)


def _camera_matrix(path: Path, values: list[float]) -> np.ndarray:
    """3x3 K from Apple's 9 values (simd_float3x3 is column-major, so transpose)."""
    if len(values) != 9:
        raise InputError(path, f"depth metadata IntrinsicMatrix has {len(values)} values, expected 9")
    k = np.array(values, np.float64).reshape(3, 3).T
    if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], [0, 0, 1]) and k[0, 1] == k[1, 0] == 0):
        raise InputError(path, f"depth metadata IntrinsicMatrix is not a camera matrix: {values}")
    return k


def _depth_metres(path: Path, raw: np.ndarray, meta: _DepthMeta) -> np.ndarray:
    """Stored integers (h, w) -> float32 depth in metres (h, w), 0 where there is none."""
    lo, hi = meta.int_range
    if raw.ndim != 2 or int(raw.max()) > hi:
        raise InputError(path, f"depth map values do not fit the metadata range {lo}..{hi}")
    fmin, fmax = meta.float_range
    value = fmin + (raw.astype(np.float32) - lo) / (hi - lo) * (fmax - fmin)
    if meta.kind == "disparity":  # Apple's disparity is 1 / depth in metres
        with np.errstate(divide="ignore"):
            value = np.where(value > 0, 1.0 / value, 0.0)
    return np.where(np.isfinite(value) & (value > 0), value, 0).astype(np.float32)


def _color_intrinsics(path: Path, meta: _DepthMeta, width: int, height: int, exif: bytes) -> Intrinsics:
    """Colour intrinsics at width x height (OpenCV pixel centres) from the calibration."""
    ref_w, ref_h = meta.reference_size
    if abs(ref_w * height - ref_h * width) > 0.01 * width * height:
        raise InputError(path, f"calibration is for a {ref_w}x{ref_h} image but the photo is "
                               f"{width}x{height} (different aspect ratio or orientation)")
    k = meta.camera_matrix
    fx, fy = _square_pixel_focal(path, k[0, 0], k[1, 1], ref_w, ref_h, exif)
    # Apple's origin is the top-left pixel's corner (the iPhone 14 gives a principal point of
    # exactly W/2, H/2); OpenCV's is the top-left pixel's centre.
    return Intrinsics(ref_w, ref_h, fx, fy, k[0, 2] - 0.5, k[1, 2] - 0.5).scaled(width, height)


def _square_pixel_focal(path: Path, fx: float, fy: float, width: int, height: int,
                        exif: bytes) -> tuple[float, float]:
    """(fx, fy), repaired with EXIF when Apple's calibration claims non-square pixels.

    Every iPhone sensor has square pixels, yet heic_depth_data.heic (iPhone 14, iOS 16.0)
    stores fx = 2085.5, fy = 2718.4. The EXIF 35 mm-equivalent focal length (rounded to 1 mm,
    so good to about 2 %) says which one is right; that value is then used for both.
    """
    if abs(fx / fy - 1) <= _SQUARE_PIXEL_TOLERANCE:
        return fx, fy
    f35 = _exif_ifd(exif).get(0xA405)  # FocalLengthIn35mmFilm
    if not f35:
        raise InputError(path, f"calibration has non-square pixels (fx={fx:.1f}, fy={fy:.1f}) and "
                               f"EXIF has no 35 mm-equivalent focal length to tell which is right")
    f_exif = float(f35) * np.hypot(width, height) / _SENSOR_35MM_DIAGONAL_MM
    f = min((fx, fy), key=lambda v: abs(v - f_exif))
    if abs(f / f_exif - 1) > 0.05:
        raise InputError(path, f"calibration (fx={fx:.1f}, fy={fy:.1f}) disagrees with the EXIF "
                               f"focal length ({f35} mm equivalent = {f_exif:.0f} px)")
    return f, f


# --- EXIF -----------------------------------------------------------------------------------

def _exif_ifd(exif: bytes) -> dict[int, object]:
    """IFD0 and the Exif sub-IFD merged ({tag: value}); empty when there is no EXIF."""
    if not exif:
        return {}
    parsed = Image.Exif()
    try:
        parsed.load(exif)
        return {**dict(parsed), **dict(parsed.get_ifd(0x8769))}
    except (SyntaxError, ValueError, struct.error, OSError):
        return {}


def _exif_rotation(path: Path, exif: bytes) -> int:
    """Degrees clockwise that turn the stored JPEG upright, from EXIF orientation (no EXIF:
    stored upright). EXIF that is present but cannot be parsed is an error: reading it as
    upright would silently turn a sideways photo into a sideways face."""
    fields = _exif_ifd(exif)
    if exif and not fields:
        raise InputError(path, "EXIF block is corrupt, so the photo's orientation is unknown")
    orientation = fields.get(0x0112, 1)
    if orientation in _EXIF_MIRRORED:
        raise InputError(path, f"EXIF orientation {orientation} mirrors the image; only rotations are supported")
    if orientation not in _EXIF_ROTATION:
        raise InputError(path, f"invalid EXIF orientation {orientation!r}")
    return _EXIF_ROTATION[orientation]


def _camera_kind(exif: bytes) -> str:
    """'truedepth' (front), 'back' or 'unknown', from EXIF LensModel ('iPhone 14 front TrueDepth camera ...')."""
    lens = str(_exif_ifd(exif).get(0xA434, "")).lower()
    return "truedepth" if "front" in lens or "truedepth" in lens else "back" if "back" in lens else "unknown"


def _first_line(e: Exception) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
