"""The refinement generator's forward pass in numpy and OpenCV: CPU inference without torch.

``networks.Generator`` (torch) trains the networks and runs them on a GPU; on a CPU this
module computes the same residual from the same weights (their state dict as arrays), so that
refine-maps does not pay torch's ~2 s import for a few GEMMs. Convolutions are im2col + one
BLAS product; the layers are those of ``networks.Generator`` (its docstring says why they are
so), with the same padding, bilinear resampling (half-pixel centres, edges clamped) and
reflected Gaussian. Images here are channel-last: (H, W, C) float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .spec import GeneratorSpec

LEAK = 0.2


def conv2d(x: np.ndarray, w: np.ndarray, b: np.ndarray | None, stride: int = 1, padding: int = 0) -> np.ndarray:
    """Cross-correlation of x (H, W, C) with w (O, C, kh, kw) (torch's layout) plus b (O,),
    zero padding: (H', W', O) with H' = (H + 2 padding - kh) // stride + 1."""
    o, c, kh, kw = w.shape
    xp = np.pad(x, ((padding, padding), (padding, padding), (0, 0))) if padding else x
    # im2col with the channels innermost: the copy moves runs of C contiguous floats
    win = sliding_window_view(xp, (kh, kw), axis=(0, 1))[::stride, ::stride].transpose(0, 1, 3, 4, 2)
    ho, wo = win.shape[:2]
    out = win.reshape(ho * wo, kh * kw * c) @ w.transpose(2, 3, 1, 0).reshape(kh * kw * c, o)
    if b is not None:
        out += b
    return out.reshape(ho, wo, o)


def leaky_relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, LEAK * x, out=x)


def pixel_unshuffle(x: np.ndarray, r: int) -> np.ndarray:
    """(H, W, C) -> (H / r, W / r, C r^2), channel c r^2 + i r + j = texel (i, j) of each block (torch's order)."""
    h, w, c = x.shape
    return np.ascontiguousarray(x.reshape(h // r, r, w // r, r, c).transpose(0, 2, 4, 1, 3)).reshape(h // r, w // r, c * r * r)


def pixel_shuffle(x: np.ndarray, r: int) -> np.ndarray:
    """The inverse of ``pixel_unshuffle``: (H, W, C r^2) -> (H r, W r, C)."""
    h, w, cr = x.shape
    c = cr // (r * r)
    return np.ascontiguousarray(x.reshape(h, w, c, r, r).transpose(0, 3, 1, 4, 2)).reshape(h * r, w * r, c)


def _linear_axis(x: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    n_in = x.shape[axis]
    src = np.maximum((np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    shape = [1] * x.ndim
    shape[axis] = n_out
    lam = (src - i0).astype(x.dtype).reshape(shape)
    return np.take(x, i0, axis=axis) * (1 - lam) + np.take(x, i1, axis=axis) * lam


def resize_bilinear(x: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, C) -> (height, width, C), bilinear with half-pixel centres, source indices clamped
    at the edges (torch's interpolate(mode='bilinear', align_corners=False))."""
    return _linear_axis(_linear_axis(x, height, 0), width, 1)


def gaussian_kernel(sigma: float) -> np.ndarray:
    """The normalised 1-D Gaussian of ``networks.gaussian_blur``: radius ceil(3 sigma), float32."""
    radius = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-radius, radius + 1, dtype=np.float32)
    k = np.exp(-0.5 * (t / np.float32(sigma)) ** 2)
    return (k / k.sum()).astype(np.float32)


def gaussian_blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian of every channel of x (H, W, C), edges reflected without repeating
    the edge texel (torch's 'reflect' padding)."""
    k = gaussian_kernel(sigma)
    chans = [cv2.sepFilter2D(np.ascontiguousarray(x[..., i]), -1, k, k, borderType=cv2.BORDER_REFLECT_101)
             for i in range(x.shape[-1])]
    return np.stack(chans, axis=-1)


def weight_shapes(spec: GeneratorSpec) -> dict[str, tuple[int, ...]]:
    """Every weight of a generator of ``spec`` and its shape (the torch module's state dict keys)."""
    w = spec.widths
    r2 = spec.shuffle ** 2
    n_out = spec.out_channels * (1 + (spec.noise_channels if spec.injects_noise else 0))

    def conv(name, o, c, k):
        return {f"{name}.weight": (o, c, k, k), f"{name}.bias": (o,)}

    shapes = {**conv("stem.0", w[0], r2 * (spec.in_channels + spec.noise_channels), 3), **conv("stem.2", w[0], w[0], 3)}
    for i in range(spec.levels):
        shapes |= conv(f"down.{i}.0", w[i + 1], w[i], 4) | conv(f"down.{i}.2", w[i + 1], w[i + 1], 3)
    for j, i in enumerate(reversed(range(spec.levels))):
        shapes |= conv(f"up.{j}.0", w[i], w[i + 1] + w[i], 3)
    shapes |= conv("head", r2 * n_out, w[0], 3)
    if spec.injects_noise:
        shapes["texture.weight"] = (spec.noise_channels, 1, spec.noise_kernel, spec.noise_kernel)
    return shapes


@dataclass(frozen=True)
class ArrayGenerator:
    """A generator's spec and weights (its torch state dict as float32 arrays, same keys)."""

    spec: GeneratorSpec
    weights: dict[str, np.ndarray]

    @property
    def multiple(self) -> int:
        return self.spec.multiple

    def _conv(self, name: str, x: np.ndarray, stride: int = 1) -> np.ndarray:
        # every U-Net convolution pads by 1 (3 x 3, and 4 x 4 at stride 2)
        return conv2d(x, self.weights[f"{name}.weight"], self.weights.get(f"{name}.bias"), stride, padding=1)

    def residual_parts(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """x (H, W, in_channels + noise_channels) -> (the U-Net's residual, the injected noise
        texture x gain or None), each (H, W, out_channels): ``networks.Generator.residual_parts``."""
        s = self.spec
        x = np.asarray(x, np.float32)
        h = leaky_relu(self._conv("stem.2", leaky_relu(self._conv("stem.0", pixel_unshuffle(x, s.shuffle)))))
        skips = []
        for i in range(s.levels):
            skips.append(h)
            h = leaky_relu(self._conv(f"down.{i}.2", leaky_relu(self._conv(f"down.{i}.0", h, stride=2))))
        for i in range(s.levels):
            skip = skips.pop()
            up = resize_bilinear(h, *skip.shape[:2])
            h = leaky_relu(self._conv(f"up.{i}.0", np.concatenate([up, skip], axis=-1)))
        r = pixel_shuffle(self._conv("head", h), s.shuffle)
        c, k = s.out_channels, s.noise_channels
        detail = None
        if s.injects_noise:
            kern = self.weights["texture.weight"]                                   # (k, 1, kh, kw)
            texture = np.stack([cv2.filter2D(np.ascontiguousarray(x[..., s.in_channels + j]), -1, kern[j, 0],
                                             borderType=cv2.BORDER_CONSTANT) for j in range(k)], axis=-1)
            detail = (r[..., c:].reshape(*r.shape[:2], k, c) * texture[..., :, None]).sum(axis=2)
            r = r[..., :c]
        if s.high_pass_sigma > 0:
            r = r - gaussian_blur(r, s.high_pass_sigma)
            detail = None if detail is None else detail - gaussian_blur(detail, s.high_pass_sigma)
        return r, detail

    def residual(self, x: np.ndarray) -> np.ndarray:
        """x (H, W, in_channels + noise_channels) -> residual (H, W, out_channels)."""
        r, detail = self.residual_parts(x)
        return r if detail is None else r + detail
