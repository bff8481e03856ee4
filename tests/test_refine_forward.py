"""refine/forward.py: the generator's numpy forward pass equals the torch module's, layer by
layer conventions included (padding, pixel shuffle order, bilinear edges, reflected blur)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from hifihead.refine import forward
from hifihead.refine.networks import ALBEDO_SPEC, NORMAL_SPEC, Generator, GeneratorSpec, gaussian_blur

SPECS = [GeneratorSpec(3, 3, width=8, levels=2, max_width=16),
         GeneratorSpec(6, 3, width=8, levels=3, max_width=16, shuffle=2, noise_channels=2, noise_kernel=5),
         GeneratorSpec(3, 3, width=8, levels=1, max_width=16, noise_channels=1, high_pass_sigma=1.5, noise_kernel=7)]


def _random_generator(spec: GeneratorSpec, seed: int) -> Generator:
    torch.manual_seed(seed)
    g = Generator(spec).eval()
    with torch.no_grad():
        for p in g.parameters():               # the zero-initialised head would hide the U-Net
            p.normal_(0, 0.3)
    return g


def _chw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]


@pytest.mark.parametrize("spec", SPECS + [ALBEDO_SPEC, NORMAL_SPEC], ids=lambda s: f"{s.in_channels}-{s.levels}-{s.noise_kernel}")
def test_weight_shapes_are_the_state_dicts(spec):
    assert forward.weight_shapes(spec) == {k: tuple(v.shape) for k, v in Generator(spec).state_dict().items()}


@pytest.mark.parametrize("i", range(len(SPECS)))
def test_residual_equals_torch(i):
    spec = SPECS[i]
    g = _random_generator(spec, i)
    side = 2 * spec.multiple
    x = np.random.default_rng(i).standard_normal((side, side + spec.multiple, spec.in_channels + spec.noise_channels),
                                                 dtype=np.float32)
    with torch.inference_mode():
        want_r, want_d = g.residual_parts(_chw(x))
    got_r, got_d = g.to_arrays().residual_parts(x)
    scale = float(want_r.abs().max())
    assert scale > 0.1
    np.testing.assert_allclose(got_r, want_r[0].numpy().transpose(1, 2, 0), atol=1e-5 * scale)
    assert (got_d is None) == (want_d is None)
    if got_d is not None:
        np.testing.assert_allclose(got_d, want_d[0].numpy().transpose(1, 2, 0), atol=1e-5 * float(want_d.abs().max()))


def test_layers_follow_torch_conventions():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((12, 8, 5), dtype=np.float32)
    t = _chw(x)
    hwc = lambda y: y[0].numpy().transpose(1, 2, 0)    # noqa: E731
    w, b = rng.standard_normal((4, 5, 4, 4), dtype=np.float32), rng.standard_normal(4, dtype=np.float32)
    np.testing.assert_allclose(forward.conv2d(x, w, b, stride=2, padding=1),
                               hwc(F.conv2d(t, torch.from_numpy(w), torch.from_numpy(b), stride=2, padding=1)), atol=1e-5)
    np.testing.assert_array_equal(forward.pixel_unshuffle(x, 2), hwc(F.pixel_unshuffle(t, 2)))
    np.testing.assert_array_equal(forward.pixel_shuffle(forward.pixel_unshuffle(x, 4), 4), x)
    for size in ((24, 16), (12, 8), (17, 5)):
        np.testing.assert_allclose(forward.resize_bilinear(x, *size),
                                   hwc(F.interpolate(t, size=size, mode="bilinear", align_corners=False)), atol=1e-5)
    np.testing.assert_allclose(forward.gaussian_blur(x, 1.2), hwc(gaussian_blur(t, 1.2)), atol=1e-5)
