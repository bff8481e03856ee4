"""Array helpers the stages share."""

from __future__ import annotations

import numpy as np


def float32(a: np.ndarray) -> np.ndarray:
    """``a`` as a float32 array of its shape. float16 (the albedo and texture bases' storage)
    goes through OpenCV's SIMD cast, which is exact as numpy's and 3-6x faster on a model's
    modes (numpy casts half floats value by value); other dtypes are numpy's cast."""
    a = np.asarray(a)
    if a.dtype != np.float16 or not 0 < a.size < 2 ** 31:
        return np.asarray(a, np.float32)
    import cv2

    return cv2.multiply(np.ascontiguousarray(a).reshape(1, -1), 1.0, dtype=cv2.CV_32F).reshape(a.shape)
