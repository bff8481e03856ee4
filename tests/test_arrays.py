"""hifihead.arrays: the shared casts give numpy's values."""

from __future__ import annotations

import numpy as np

from hifihead.arrays import float32


def test_float32_of_half_floats_is_numpys_cast():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 300, (7, 33, 5, 3)).astype(np.float16)
    a.flat[:8] = [np.inf, -np.inf, np.nan, 65504, 6e-8, -0.0, 0.0, -6e-8]   # specials, subnormals
    got = float32(a[:, 1::2])                                               # a strided view too
    want = a[:, 1::2].astype(np.float32)
    assert got.dtype == np.float32 and got.shape == want.shape
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(want))
    assert float32(np.zeros((0, 3), np.float16)).shape == (0, 3)
    x = np.arange(6.0)
    assert float32(x).dtype == np.float32 and np.array_equal(float32(x), x)
