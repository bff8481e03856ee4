"""Training patches: square crops centred in the face region, kept in a bounded bank.

A bank row holds 13 channels of one patch (float16): fitted albedo (sRGB-encoded, 3), fitted
normal (3), truth albedo (sRGB, 3), truth normal (3), face mask (1). New heads replace the
oldest rows, so the bank mixes many augmented heads within a fixed memory.
"""

from __future__ import annotations

import numpy as np

from ..color import srgb_encode

CHANNELS = 13
FIT_ALBEDO, FIT_NORMAL, TRUE_ALBEDO, TRUE_NORMAL, MASK = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                                          slice(12, 13))


def patch_corners(face: np.ndarray, size: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) top-left (row, col) of size x size crops whose centre is a face texel."""
    rows, cols = np.nonzero(face)
    pick = rng.integers(len(rows), size=n)
    h, w = face.shape
    r = np.clip(rows[pick] - size // 2, 0, h - size)
    c = np.clip(cols[pick] - size // 2, 0, w - size)
    return np.stack([r, c], axis=1)


def stack_maps(fit_albedo: np.ndarray, fit_normal: np.ndarray, true_albedo: np.ndarray,
               true_normal: np.ndarray, face: np.ndarray) -> np.ndarray:
    """(H, W, 13) float16 of one head: the bank's channel layout (albedo sRGB-encoded)."""
    return np.concatenate([srgb_encode(fit_albedo), fit_normal, srgb_encode(true_albedo), true_normal,
                           face[..., None].astype(np.float32)], axis=-1).astype(np.float16)


class PatchBank:
    def __init__(self, capacity: int, size: int):
        self.data = np.zeros((capacity, CHANNELS, size, size), np.float16)
        self.size, self.filled, self._next = size, 0, 0

    def add(self, stacked: np.ndarray, corners: np.ndarray) -> None:
        """Crops of ``stacked`` (H, W, 13) at ``corners`` (n, 2) into the oldest rows."""
        s = self.size
        for r, c in corners:        # n crops (tens), each one vectorised copy
            self.data[self._next] = stacked[r:r + s, c:c + s].transpose(2, 0, 1)
            self._next = (self._next + 1) % len(self.data)
            self.filled = min(self.filled + 1, len(self.data))

    def batch(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 13, S, S) float32 random rows."""
        return self.data[rng.integers(self.filled, size=n)].astype(np.float32)
