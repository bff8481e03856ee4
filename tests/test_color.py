import numpy as np

from hifihead.color import srgb_decode, srgb_decode_8bit, srgb_encode


def test_8bit_decode_is_the_transfer_function_of_every_value():
    img = np.arange(256, dtype=np.uint8).reshape(16, 16)[..., None].repeat(3, axis=2)
    lin = srgb_decode_8bit(img)
    assert lin.dtype == np.float32 and lin.shape == img.shape
    assert np.array_equal(lin, srgb_decode(img.astype(np.float32) / 255.0))
    assert np.allclose(np.round(srgb_encode(lin) * 255), img)
    # other integer types keep the arithmetic (values 0..255 assumed)
    assert np.array_equal(srgb_decode_8bit(img.astype(np.uint16)), lin)
