"""iPhone Portrait-mode reader, on three real TrueDepth selfies (../shared/data/iphone-portrait-depth).

heic_face_data.heic: iPhone 14, frontal; heic_depth_data.heic: same person, chin up (its
calibration claims fx != fy); jpeg_depth_data.jpg: iPhone XS, another person, chin up.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared
from hifihead.capture import portrait
from hifihead.capture.camera import rotate_image
from hifihead.capture.folder import Capture

DATA = ("iphone-portrait-depth",)
PHOTOS = ("heic_face_data.heic", "heic_depth_data.heic", "jpeg_depth_data.jpg")
COLOR_SIZE = (2316, 3088)  # (width, height) as stored: upright portrait, EXIF orientation 1
DEPTH_SIZE = (480, 640)


def photo(name: str) -> Path:
    return shared(*DATA, name)


def ingest(run_cli, out: Path, *args) -> Capture:
    result = run_cli("ingest", *args, "--out", out)
    assert result.exit_code == 0, result.output
    return Capture(out)  # reads and validates the manifest against its schema


def face_depth(depth: np.ndarray) -> float:
    """Median depth (m) in a centre box that covers eyes, nose and cheeks in all three photos."""
    h, w = depth.shape
    return float(np.median(depth[int(0.30 * h):int(0.50 * h), int(0.35 * w):int(0.65 * w)]))


@pytest.mark.parametrize("name", PHOTOS)
def test_single_photo(run_cli, tmp_path, name):
    cap = ingest(run_cli, tmp_path / "cap", photo(name))
    m = cap.manifest
    assert m["source"] == {"kind": "iphone-portrait", "path": str(photo(name)), "camera": "truedepth"}
    assert m["mode"] == "stills" and len(cap) == 1
    assert cap.frames[0].source == name and cap.frames[0].timestamp == 0
    assert m["depth"]["registration"] == {"kind": "same_viewpoint"}

    color, depth = cap.color(0), cap.depth(0)
    assert (color.shape[1], color.shape[0]) == COLOR_SIZE and color.dtype == np.uint8
    assert (depth.shape[1], depth.shape[0]) == DEPTH_SIZE and depth.dtype == np.float32
    assert cap.frames[0].color.endswith(".jpg" if name.endswith(".jpg") else ".png")
    assert cap.rotation_to_upright == 0
    upright = rotate_image(color, cap.rotation_to_upright)
    assert upright.shape[0] > upright.shape[1]

    # TrueDepth front camera: fx of 2718-2891 px at 2316 px wide (~42-46 degrees across).
    k, dk = cap.color_intrinsics(0), cap.depth_intrinsics(0)
    assert 1.1 < k.fx / k.width < 1.3
    assert k.fx == pytest.approx(k.fy, rel=0.01)  # also for the photo whose XMP says otherwise
    assert k.cx == pytest.approx((k.width - 1) / 2, rel=0.02)
    assert k.cy == pytest.approx((k.height - 1) / 2, rel=0.02)
    assert k.distortion == ()
    assert (dk.width, dk.height) == DEPTH_SIZE
    assert dk.fx == pytest.approx(k.fx * DEPTH_SIZE[0] / COLOR_SIZE[0])

    assert 0.30 < face_depth(depth) < 0.45
    assert 0.2 < depth[depth > 0].min() and depth.max() < 3.0


def test_depth_survives_the_capture_folder(run_cli, tmp_path):
    """The stored EXR holds exactly the depth decoded from the photo."""
    name = PHOTOS[0]
    cap = ingest(run_cli, tmp_path / "cap", photo(name))
    decoded = portrait._read_photo(photo(name)).depth_m
    assert np.array_equal(cap.depth(0), decoded), "depth/000000.exr differs from the photo's depth map"


def test_jpeg_colour_is_kept_as_stored(run_cli, tmp_path):
    cap = ingest(run_cli, tmp_path / "cap", photo("jpeg_depth_data.jpg"))
    stored = (cap.root / cap.frames[0].color).read_bytes()
    assert photo("jpeg_depth_data.jpg").read_bytes().startswith(stored)


def test_three_photos_make_one_stills_capture(run_cli, tmp_path):
    cap = ingest(run_cli, tmp_path / "cap", *(photo(n) for n in PHOTOS))
    assert len(cap) == 3 and cap.manifest["mode"] == "stills"
    assert [f.source for f in cap.frames] == list(PHOTOS)
    assert [f.timestamp for f in cap.frames] == [0, 1, 2]
    assert [cap.color_intrinsics(i).fx for i in range(3)] == pytest.approx([2720.72, 2718.40, 2890.63], abs=0.01)
    for i in range(3):
        assert 0.30 < face_depth(cap.depth(i)) < 0.45


def test_folder_is_read_in_name_order(run_cli, tmp_path):
    folder = shared(*DATA)
    cap = ingest(run_cli, tmp_path / "cap", folder)
    assert cap.manifest["source"]["path"] == str(folder)
    assert [f.source for f in cap.frames] == sorted(PHOTOS)


def test_photo_in_another_orientation_is_turned_to_match(run_cli, tmp_path):
    # The XS JPEG with its EXIF orientation patched from 1 to 6 ("turn 90 degrees clockwise").
    data = photo("jpeg_depth_data.jpg").read_bytes()
    tag = b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x01"  # big-endian IFD entry: Orientation = 1
    assert data.count(tag) == 1
    rotated = tmp_path / "rotated.jpg"
    rotated.write_bytes(data.replace(tag, tag[:-1] + b"\x06"))

    alone = ingest(run_cli, tmp_path / "alone", rotated)
    assert alone.rotation_to_upright == 90 and alone.frames[0].color.endswith(".jpg")

    cap = ingest(run_cli, tmp_path / "cap", photo(PHOTOS[0]), rotated)
    assert cap.rotation_to_upright == 0  # the first photo's
    k, color, depth = cap.color_intrinsics(1), cap.color(1), cap.depth(1)
    assert (color.shape[1], color.shape[0]) == (k.width, k.height) == COLOR_SIZE[::-1]
    assert depth.shape == (DEPTH_SIZE[0], DEPTH_SIZE[1])
    original = portrait._read_photo(photo("jpeg_depth_data.jpg"))
    assert k == original.color_k.rotated(90)


def test_corrupt_exif_is_an_error_not_upright(run_cli, tmp_path):
    """A JPEG whose EXIF cannot be parsed has an unknown orientation: one error line, exit 2,
    rather than a capture silently taken as upright."""
    data = photo("jpeg_depth_data.jpg").read_bytes()
    at = data.index(b"Exif\x00\x00") + 6
    broken = tmp_path / "broken_exif.jpg"
    broken.write_bytes(data[:at] + b"QQ" + data[at + 2:])        # the TIFF byte-order mark
    r = run_cli("ingest", broken, "--out", tmp_path / "cap")
    assert r.exit_code == 2 and "EXIF" in r.output and "corrupt" in r.output
    assert not (tmp_path / "cap").exists()


def test_rotate_option_overrides(run_cli, tmp_path):
    cap = ingest(run_cli, tmp_path / "cap", photo("jpeg_depth_data.jpg"), "--rotate", "180")
    assert cap.rotation_to_upright == 180


def test_detect():
    assert portrait.detect([photo(n) for n in PHOTOS])
    assert portrait.detect([shared(*DATA)])
    assert not portrait.detect([shared(*DATA, "LICENSE")])


def _truncated_heic(tmp_path: Path) -> Path:
    p = tmp_path / "truncated.heic"
    p.write_bytes(photo("heic_face_data.heic").read_bytes()[:500_000])
    return p


def _truncated_jpeg(tmp_path: Path) -> Path:
    p = tmp_path / "truncated.jpg"
    p.write_bytes(photo("jpeg_depth_data.jpg").read_bytes()[:950_000])
    return p


def _plain_jpeg(tmp_path: Path) -> Path:
    p = tmp_path / "plain.jpg"
    cv2.imwrite(str(p), np.full((64, 48, 3), 128, np.uint8))
    return p


def _no_calibration(tmp_path: Path) -> Path:
    # Rename the XMP element (same length, so HEIF item offsets stay valid).
    data = photo("heic_face_data.heic").read_bytes()
    p = tmp_path / "no_calibration.heic"
    p.write_bytes(data.replace(b"depthData:IntrinsicMatrix>", b"depthData:IntrinsicMatrjx>"))
    return p


@pytest.mark.parametrize("make, fmt, problem", [
    (_truncated_heic, "auto", "truncated"),
    (_truncated_jpeg, "auto", "truncated"),
    (_plain_jpeg, "auto", "unknown capture format"),
    (_plain_jpeg, "portrait", portrait.NO_DEPTH),
    (_no_calibration, "auto", "lacks IntrinsicMatrix"),
])
def test_bad_input_exits_2_and_writes_nothing(run_cli, tmp_path, make, fmt, problem):
    bad = make(tmp_path)
    out = tmp_path / "cap"
    result = run_cli("ingest", bad, "--format", fmt, "--out", out)
    assert result.exit_code == 2
    assert bad.name in result.stderr and problem in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [bad.name]  # no temporary folder left


def test_one_bad_photo_among_good_ones_names_it(run_cli, tmp_path):
    bad = _plain_jpeg(tmp_path)
    result = run_cli("ingest", photo(PHOTOS[0]), bad, "--format", "portrait", "--out", tmp_path / "cap")
    assert result.exit_code == 2 and f"{bad}: {portrait.NO_DEPTH}" in result.stderr
    assert not (tmp_path / "cap").exists()
