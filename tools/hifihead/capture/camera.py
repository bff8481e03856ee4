"""Pinhole intrinsics and image orientation (OpenCV convention: x right, y down, z forward)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    Pixel centres are at integer coordinates (OpenCV): the top-left pixel's centre is (0, 0).
    ``distortion`` holds OpenCV coefficients (k1, k2, p1, p2, k3) when the image is not
    undistorted, else is empty.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=())

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera sampled at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        # pixel centres at integers: x' + 0.5 = (x + 0.5) * s
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def rotated(self, degrees_cw: int) -> "Intrinsics":
        """Intrinsics of the image rotated by ``degrees_cw`` (0, 90, 180, 270) clockwise."""
        d = degrees_cw % 360
        w, h = self.width, self.height
        if d == 0:
            return self
        if d % 90:
            raise ValueError(f"rotation must be a multiple of 90 degrees, got {degrees_cw}")
        dist = _rotated_distortion(self.distortion, d)
        if d == 90:   # (x, y) -> (h-1-y, x)
            return replace(self, width=h, height=w, fx=self.fy, fy=self.fx, cx=h - 1 - self.cy, cy=self.cx,
                           distortion=dist)
        if d == 180:  # (x, y) -> (w-1-x, h-1-y)
            return replace(self, cx=w - 1 - self.cx, cy=h - 1 - self.cy, distortion=dist)
        # 270: (x, y) -> (y, w-1-x)
        return replace(self, width=h, height=w, fx=self.fy, fy=self.fx, cx=self.cy, cy=w - 1 - self.cx,
                       distortion=dist)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3) to pixels (N, 2), ignoring distortion."""
        p = np.asarray(points, np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Intrinsics":
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]),
                   float(d["cy"]), tuple(float(x) for x in d.get("distortion", ())))


def _rotated_distortion(dist: tuple[float, ...], d: int) -> tuple[float, ...]:
    """OpenCV coefficients after rotating the image ``d`` (90, 180, 270) degrees clockwise.

    Radial terms (k1, k2, k3, k4-k6) do not change; the tangential pair (p1, p2) turns with
    the axes (90 degrees: x' = -y, y' = x gives p1' = p2, p2' = -p1).
    """
    if len(dist) < 4:
        return dist
    if any(dist[8:]):
        raise ValueError("rotating thin-prism or tilt distortion terms is not supported")
    p1, p2 = dist[2], dist[3]
    p = {90: (p2, -p1), 180: (-p1, -p2), 270: (-p2, p1)}[d]
    return (dist[0], dist[1], *p, *dist[4:])


def rotation_matrix(degrees_cw: int) -> np.ndarray:
    """3x3 rotation taking camera coordinates of an image to those of the same image turned
    ``degrees_cw`` clockwise (a roll of the camera about its optical axis), consistent with
    ``Intrinsics.rotated`` and ``rotate_image``."""
    d = degrees_cw % 360
    if d % 90:
        raise ValueError(f"rotation must be a multiple of 90 degrees, got {degrees_cw}")
    # turning the image 90 degrees clockwise sends (X, Y, Z) to (-Y, X, Z)
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return np.linalg.matrix_power(quarter, d // 90)


def rotate_image(img: np.ndarray, degrees_cw: int) -> np.ndarray:
    """Rotate an (H, W[, C]) image clockwise by a multiple of 90 degrees (matches ``Intrinsics.rotated``)."""
    d = degrees_cw % 360
    if d % 90:
        raise ValueError(f"rotation must be a multiple of 90 degrees, got {degrees_cw}")
    if d == 0:
        return np.ascontiguousarray(img)
    if img.dtype in _CV_ROTATABLE and (img.ndim == 2 or (img.ndim == 3 and 1 < img.shape[2] <= 4)):
        import cv2      # the same pixels as np.rot90, ~10x less CPU (a blocked transpose)
        return cv2.rotate(np.ascontiguousarray(img), _CV_ROTATE[d])
    # np.rot90 turns counter-clockwise for positive k
    return np.ascontiguousarray(np.rot90(img, k=-(d // 90)))


def stored_rows(region: tuple[int, int, int, int], degrees_cw: int, stored_shape: tuple[int, ...]) -> tuple[int, int]:
    """The rows (r0, r1) of a stored image that hold the pixels (x0, y0, x1, y1) of the image
    turned ``degrees_cw`` clockwise (``rotate_image``)."""
    x0, y0, x1, y1 = region
    h = stored_shape[0]
    return {0: (y0, y1), 90: (h - x1, h - x0), 180: (h - y1, h - y0), 270: (x0, x1)}[degrees_cw % 360]


_CV_ROTATABLE = tuple(np.dtype(t) for t in (np.uint8, np.int8, np.uint16, np.int16, np.int32, np.float32, np.float64))
_CV_ROTATE = {90: 0, 180: 1, 270: 2}    # cv2.ROTATE_90_CLOCKWISE, ROTATE_180, ROTATE_90_COUNTERCLOCKWISE
