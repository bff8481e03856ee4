"""Five-point face alignment to the ArcFace / SFace 112x112 template, differentiable warp.

Points are image pixel coordinates with pixel centres at integers (OpenCV convention).
Order (ArcFace's): subject's right eye centre (image left on a frontal face), subject's left
eye centre, nose tip, subject's right mouth corner, subject's left mouth corner.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

# ArcFace's reference points for a 112x112 crop (insightface / OpenCV FaceRecognizerSF).
TEMPLATE_112 = np.array([[38.2946, 51.6963], [73.5318, 51.5014], [56.0252, 71.7366],
                         [41.5493, 92.3655], [70.7299, 92.2041]], np.float64)

# MediaPipe FaceMesh (478, refined) indices. MediaPipe's "right" is the subject's right.
_MP_IRIS = (468, 473)                       # iris centres: subject's right, left
_MP_EYE_CORNERS = ((33, 133), (362, 263))   # fallback when an iris is missing
_MP_NOSE_TIP = 1
_MP_MOUTH = (61, 291)                       # subject's right, left mouth corner


def template(size: int = 112) -> np.ndarray:
    """(5, 2) template points for a size x size crop (ArcFace's, scaled)."""
    return TEMPLATE_112 * (size / 112.0)


def five_points(points2d: np.ndarray) -> np.ndarray:
    """MediaPipe 478 landmarks (478, 2) pixels (NaN rows allowed) -> (5, 2) ArcFace points.

    Eye centres are the iris centres, or the mean of the eye's two corners when the iris is
    missing; a point whose landmarks are all missing is NaN.
    """
    p = np.asarray(points2d, np.float64)
    if p.shape != (478, 2):
        raise ValueError(f"expected (478, 2) MediaPipe landmarks, got {p.shape}")
    eyes = []
    for iris, corners in zip(_MP_IRIS, _MP_EYE_CORNERS):
        e = p[iris]
        if not np.isfinite(e).all():
            c = p[list(corners)]
            e = c.mean(0) if np.isfinite(c).all() else np.full(2, np.nan)
        eyes.append(e)
    return np.stack([eyes[0], eyes[1], p[_MP_NOSE_TIP], p[_MP_MOUTH[0]], p[_MP_MOUTH[1]]])


def similarity(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares similarity (Umeyama, no reflection) mapping src (N, 2) onto dst (N, 2):
    (2, 3) [sR | t]."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, d])
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = (S * np.diag(D)).sum() / var
    return np.concatenate([s * R, (md - s * R @ ms)[:, None]], axis=1)


def alignment_matrix(points5: np.ndarray, size: int = 112) -> np.ndarray:
    """(5, 2) image points -> (2, 3) similarity mapping image pixels to the size x size
    template (``cv2.warpAffine(img, M, (size, size))`` gives the aligned crop). NaN points
    are ignored; at least two must be finite."""
    p = np.asarray(points5, np.float64)
    ok = np.isfinite(p).all(axis=1)
    if ok.sum() < 2:
        raise ValueError("alignment needs at least two finite points")
    return similarity(p[ok], template(size)[ok])


def _invert_affine(M: torch.Tensor) -> torch.Tensor:
    """(B, 2, 3) -> (B, 2, 3) inverse affine maps."""
    A, t = M[:, :, :2], M[:, :, 2:]
    Ai = torch.linalg.inv(A)
    return torch.cat([Ai, -Ai @ t], dim=2)


def warp(images: torch.Tensor, M, size: int = 112) -> torch.Tensor:
    """Aligned crops by bilinear sampling, differentiable w.r.t. images.

    images: (B, 3, H, W) float; M: (B, 2, 3) (or (2, 3), shared) torch or numpy, mapping image
    pixels to crop pixels (``alignment_matrix``). Returns (B, 3, size, size); outside the
    image is 0, like ``cv2.warpAffine`` with its default border.
    """
    B, _, H, W = images.shape
    M = torch.as_tensor(np.asarray(M) if not torch.is_tensor(M) else M, dtype=images.dtype, device=images.device)
    if M.ndim == 2:
        M = M.expand(B, 2, 3)
    Mi = _invert_affine(M.to(torch.float64)).to(images.dtype)
    ys, xs = torch.meshgrid(torch.arange(size, dtype=images.dtype, device=images.device),
                            torch.arange(size, dtype=images.dtype, device=images.device), indexing="ij")
    crop = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(1, -1, 3)   # (1, S*S, 3)
    src = crop @ Mi.transpose(1, 2)                                                # (B, S*S, 2) image pixels
    # pixel centre k sits at normalised (2k + 1) / W - 1 with align_corners=False
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=images.dtype, device=images.device)
    grid = ((src + 0.5) * scale - 1.0).reshape(B, size, size, 2)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
