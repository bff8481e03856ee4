import numpy as np

from hifihead.color import srgb_decode, srgb_decode_8bit, srgb_encode, srgb_encode_8bit


def test_8bit_decode_is_the_transfer_function_of_every_value():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)[..., None].repeat(3, axis=2)
    lin = srgb_decode_8bit(img)
    assert lin.dtype == np.float32 and lin.shape == img.shape
    assert np.array_equal(lin, srgb_decode(img.astype(np.float32) / 255.0))
    assert np.allclose(np.round(srgb_encode(lin) * 255), img)
    # other integer types keep the arithmetic (values 0..255 assumed)
    assert np.array_equal(srgb_decode_8bit(img.astype(np.uint16)), lin)


def test_encode_is_the_transfer_function_formula():
    # the in-place encoding has the values of the formula as numpy evaluates it, bit for bit
    def formula(v):
        x = np.clip(np.asarray(v), 0, 1)
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(x.dtype)

    rng = np.random.default_rng(0)
    f32 = np.concatenate([rng.random(200_000, dtype=np.float32) ** 3, np.float32([0, 0.0031308, 1, -0.5, 2, np.nan]),
                          np.nextafter(np.float32(0.0031308), np.float32([0, 1]))])
    for x in (f32, f32.astype(np.float64), f32.reshape(-1, 2)):
        got = srgb_encode(x)
        assert got.dtype == x.dtype and got.shape == x.shape
        np.testing.assert_array_equal(got, formula(x))
    assert float(srgb_encode(0.5)) == float(formula(0.5))


def test_8bit_encode_is_the_previews_rounding():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.random(100_000, dtype=np.float32), np.float32([-1, 0, 1, 2])])
    for v in (x, x.astype(np.float64)):
        np.testing.assert_array_equal(srgb_encode_8bit(v), np.round(srgb_encode(np.clip(v, 0, 1)) * 255).astype(np.uint8))
