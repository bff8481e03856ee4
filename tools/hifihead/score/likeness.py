"""Likeness by ranking: how recognisable a reconstruction's render is among other people.

The paper's identity verification (its Table "tab:id"): render each reconstruction, compute
a face feature of the render and of a gallery of photos (the person's own photo among many
distractors), and report the share of distractor photos closer to the render than the
person's own photo (the ranking percentage; 0 % = the own photo is the nearest).

Features (each on every image's MediaPipe 478 landmarks; ``FaceDescriber.describe``):

- ``sface``: SFace embedding of the ArcFace-aligned 112x112 crop, distance 1 - cosine. This is
  the network optimize's identity loss uses: a likeness judged by it is circular.
- ``lbp``: uniform LBP (8 neighbours, radius 1; 58 uniform codes + 1 for the rest) histograms
  over a 10x10 grid of a grey 96x96 crop of the inner face (the ArcFace template zoomed 1.5x
  about its centre: brows to chin, no background), blurred by sigma 1 px against sensor
  noise, chi-square distance (Ahonen, Hadid and Pietikainen 2006). Non-learned: nothing in
  the fit optimised it. Crop, grid and blur were chosen on 36 heads of the distractor
  population (other-session photo and still render against 35 others), never a test head.
- ``shape``: the 468 FaceMesh points, similarity-aligned to the five ArcFace points' template,
  each coordinate divided by its spread over the gallery, Euclidean distance: the face's 2D
  geometry as a landmark detector sees it. Partly optimised (optimize's landmark term fits
  the model's landmark vertices to FaceMesh points on the input), so not independent.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..identity import align, load_network

FEATURES = ("sface", "lbp", "shape")
LBP_SIZE = 96           # aligned crop side for LBP, pixels
LBP_ZOOM = 1.5          # the ArcFace template magnified about the crop centre: the inner face
LBP_BLUR = 1.0          # Gaussian sigma (crop pixels) before the codes
LBP_GRID = 10           # cells per side
LBP_BINS = 59
MAX_SIDE = 640          # larger images are reduced to this (a capture frame's size) before description


def _uniform_table() -> np.ndarray:
    """(256,) 8-bit LBP code -> bin: the 58 codes with at most two 0/1 transitions around
    the circle get bins 0..57 (in code order), every other code bin 58."""
    codes = np.arange(256)
    bits = (codes[:, None] >> np.arange(8)) & 1
    transitions = (bits != np.roll(bits, 1, axis=1)).sum(axis=1)
    table = np.full(256, LBP_BINS - 1, np.int64)
    uniform = transitions <= 2
    table[uniform] = np.arange(uniform.sum())
    return table


_UNIFORM = _uniform_table()
# the 8 neighbours in circular order (row, col offsets)
_RING = ((-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1))


def lbp_codes(gray: np.ndarray) -> np.ndarray:
    """(H, W) grey image -> (H-2, W-2) uniform-LBP bins (0..58) of the interior pixels."""
    g = np.asarray(gray, np.float32)
    h, w = g.shape
    centre = g[1:-1, 1:-1]
    code = np.zeros(centre.shape, np.int64)
    for k, (dr, dc) in enumerate(_RING):
        code |= (g[1 + dr:h - 1 + dr, 1 + dc:w - 1 + dc] >= centre).astype(np.int64) << k
    return _UNIFORM[code]


def lbp_histograms(gray: np.ndarray, grid: int = LBP_GRID) -> np.ndarray:
    """(S, S) grey aligned crop -> (grid * grid, 59) per-cell LBP histograms, each summing to 1."""
    codes = lbp_codes(gray)
    n = codes.shape[0]
    cell = np.minimum(np.arange(n) * grid // n, grid - 1)
    index = (cell[:, None] * grid + cell[None, :]) * LBP_BINS + codes
    hist = np.bincount(index.ravel(), minlength=grid * grid * LBP_BINS).reshape(grid * grid, LBP_BINS)
    return hist / np.maximum(hist.sum(axis=1, keepdims=True), 1)


def chi_square(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Chi-square distance between histograms a (..., C, B) and b (..., C, B), summed over
    cells and bins -> (...)."""
    s = a + b
    return np.where(s > 0, (a - b) ** 2 / np.where(s > 0, s, 1), 0).sum(axis=(-2, -1))


def lbp_crop(image: np.ndarray, five: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 image + its (5, 2) ArcFace points -> (LBP_SIZE, LBP_SIZE) float32 grey
    crop of the inner face, blurred by LBP_BLUR."""
    M = align.alignment_matrix(five, LBP_SIZE)
    c = LBP_SIZE / 2.0
    M = np.concatenate([LBP_ZOOM * M[:, :2], (LBP_ZOOM * M[:, 2] + (1 - LBP_ZOOM) * c)[:, None]], axis=1)
    crop = cv2.warpAffine(np.ascontiguousarray(image[..., :3]), M, (LBP_SIZE, LBP_SIZE), flags=cv2.INTER_LINEAR)
    return cv2.GaussianBlur(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), LBP_BLUR)


def normalised_shape(points: np.ndarray) -> np.ndarray:
    """MediaPipe points (478, 2) -> (468, 2): the FaceMesh points (iris left out) mapped by the
    similarity that puts the five ArcFace points on their 112 px template."""
    M = align.alignment_matrix(align.five_points(points))
    p = points[:468]
    return p @ M[:, :2].T + M[:, 2]


@dataclass
class FaceFeatures:
    """Features of one image: sface (128,) unit vector, lbp (100, 59) histograms, shape (468, 2)
    template pixels, points (478, 2) the detected landmarks (image pixels)."""

    sface: np.ndarray
    lbp: np.ndarray
    shape: np.ndarray
    points: np.ndarray


class FaceDescriber:
    """Landmarks (MediaPipe FaceMesh, still images) and the three features of a face image."""

    def __init__(self):
        from ..frames.landmarks import MediaPipeFaceMesh   # imports mediapipe
        self.detector = MediaPipeFaceMesh(tracking=False)
        self.net = load_network("sface")

    def describe(self, image: np.ndarray) -> FaceFeatures | None:
        """(H, W, 3) uint8 sRGB upright image -> its features, or None without a face.
        Images larger than MAX_SIDE are area-reduced first (aligned crops are sampled
        bilinearly: a large photo would otherwise alias); points are in the reduced image."""
        image = np.ascontiguousarray(image[..., :3])
        h, w = image.shape[:2]
        if max(h, w) > MAX_SIDE:
            s = MAX_SIDE / max(h, w)
            image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        found = self.detector.detect(image)
        if found is None:
            return None
        pts = found.points
        five = align.five_points(pts)
        img = torch.tensor(image, dtype=torch.float32).permute(2, 0, 1)[None] / 255.0
        with torch.no_grad():
            crop = align.warp(img, align.alignment_matrix(five, self.net.input_size)[None], self.net.input_size)
            sface = self.net.embed(crop)[0].numpy().astype(np.float64)
        return FaceFeatures(sface=sface, lbp=lbp_histograms(lbp_crop(image, five)), shape=normalised_shape(pts),
                            points=pts)

    def close(self) -> None:
        self.detector.close()


@dataclass
class Gallery:
    """Stacked features of N gallery photos: sface (N, 128), lbp (N, 100, 59), shape (N, 468, 2)."""

    sface: np.ndarray
    lbp: np.ndarray
    shape: np.ndarray

    @classmethod
    def of(cls, feats: list[FaceFeatures]) -> "Gallery":
        return cls(np.stack([f.sface for f in feats]), np.stack([f.lbp for f in feats]),
                   np.stack([f.shape for f in feats]))

    def shape_spread(self) -> np.ndarray:
        """(468, 2) per-coordinate standard deviation over the gallery (the shape metric's scale)."""
        return np.maximum(self.shape.std(axis=0), 1e-6)


def distances(probe: FaceFeatures, gallery: Gallery, spread: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per feature, the distance (N,) of the probe to every gallery photo (smaller = more alike).
    spread: the shape metric's per-coordinate scale (default: the gallery's own spread)."""
    spread = gallery.shape_spread() if spread is None else spread
    return {
        "sface": 1.0 - gallery.sface @ probe.sface,
        "lbp": chi_square(gallery.lbp, probe.lbp[None]),
        "shape": np.sqrt((((gallery.shape - probe.shape[None]) / spread) ** 2).sum(axis=(1, 2))),
    }


def rank(d: np.ndarray, true_index: int) -> tuple[float, bool]:
    """Distances (N,) of one probe to the gallery and the index of the person's own photo ->
    (ranking percentage: share of the other N-1 photos strictly closer, in %; top-1: none is
    as close or closer)."""
    d = np.asarray(d, np.float64)
    others = np.delete(d, true_index)
    return float(100.0 * (others < d[true_index]).mean()), bool((others > d[true_index]).all())
