"""The two refinement networks: a compact residual U-Net generator and a PatchGAN critic.

Shapes: images are (B, C, H, W) float32 tensors. Albedo enters sRGB-encoded in [0, 1],
normals as unit (x, y, z) in [-1, 1]. H and W must be multiples of ``Generator.multiple``.

The generator predicts a residual added to the fitted map (the paper's networks refine a
fitted map, they do not draw it): its last layer starts at zero, so an untrained network is
the identity and training only has to learn the missing detail. To be cheap on CPU the full
resolution is reached by pixel (un)shuffle (as ESPCN super-resolution does): the U-Net runs
at 1 / ``shuffle`` of the resolution and its last layer predicts each shuffle x shuffle
block of residual texels. No normalisation layers: batch or instance statistics would make a tile's output
depend on the rest of the tile, and tiled inference must match whole-image inference.

Stochastic detail (docs/refine.md): a generator with ``noise_channels`` > 0 also reads that
many channels of per-texel Gaussian noise after its conditional input (x = [condition,
noise]), from which it draws pores and hairs it cannot place from the fit (seeded: the same
noise map at inference). Besides going through the U-Net, the noise is injected at full
resolution as StyleGAN does (Karras et al. 2019): a learned ``noise_kernel`` x ``noise_kernel``
filter shapes it into a texture whose per-texel gain is one more output map of the U-Net,
so that "how much detail, where" is learnt from the fit in a few hundred steps. With ``high_pass_sigma`` > 0 the residual keeps only its high band
(r - Gaussian(r, sigma)): the network writes detail, the fit keeps the low-frequency colour.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .forward import ArrayGenerator
from .spec import GeneratorSpec   # noqa: F401 (also imported from here)


@dataclass(frozen=True)
class DiscriminatorSpec:
    in_channels: int          # condition + image + residual channels
    width: int = 32
    layers: int = 3           # stride-2 convolutions (receptive field 34 / 70 px for 2 / 3)

    def to_dict(self) -> dict:
        return asdict(self)


def _act() -> nn.Module:
    return nn.LeakyReLU(0.2, inplace=True)


class Generator(nn.Module):
    """Residual U-Net: ``forward(x, base) = base + residual(x)``."""

    NOISE_GAIN_INIT = 1e-3
    NOISE_BLOB_SIGMA = 0.8

    def __init__(self, spec: GeneratorSpec):
        super().__init__()
        self.spec = spec
        widths = spec.widths
        c_in = spec.in_channels + spec.noise_channels
        self.stem = nn.Sequential(nn.Conv2d(spec.shuffle ** 2 * c_in, widths[0], 3, padding=1), _act(),
                                  nn.Conv2d(widths[0], widths[0], 3, padding=1), _act())
        self.down = nn.ModuleList(
            nn.Sequential(nn.Conv2d(widths[i], widths[i + 1], 4, stride=2, padding=1), _act(),
                          nn.Conv2d(widths[i + 1], widths[i + 1], 3, padding=1), _act())
            for i in range(spec.levels))
        self.up = nn.ModuleList(
            nn.Sequential(nn.Conv2d(widths[i + 1] + widths[i], widths[i], 3, padding=1), _act())
            for i in reversed(range(spec.levels)))
        self.inject = spec.injects_noise
        # the U-Net's outputs: the residual, and with injection a gain map per noise channel
        # and output channel (pores and hairs darken red more than blue)
        n_out = spec.out_channels * (1 + (spec.noise_channels if self.inject else 0))
        self.head = nn.Conv2d(widths[0], spec.shuffle ** 2 * n_out, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        if self.inject:
            # noise -> one texture per noise channel; starts as Gaussian blobs of ~pore size
            # (sigma 0.8 texels, unit variance): white noise puts its energy finer than skin's
            self.texture = nn.Conv2d(spec.noise_channels, spec.noise_channels, spec.noise_kernel,
                                     padding=spec.noise_kernel // 2, groups=spec.noise_channels, bias=False)
            t = torch.arange(spec.noise_kernel, dtype=torch.float32) - spec.noise_kernel // 2
            blob = torch.exp(-0.5 * (t[:, None] ** 2 + t[None] ** 2) / self.NOISE_BLOB_SIGMA ** 2)
            with torch.no_grad():
                self.texture.weight.copy_((blob / blob.norm()).expand_as(self.texture.weight))
                # a small gain to start from: at gain 0 no detail loss can reach the noise (the
                # energy of fit + gain x texture is flat in the gain there); 1e-3 is ~1/4 of an 8-bit step
                self.head.bias.view(n_out, spec.shuffle ** 2)[spec.out_channels:] = self.NOISE_GAIN_INIT

    @property
    def multiple(self) -> int:
        return self.spec.multiple

    def residual_parts(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x (B, in_channels + noise_channels, H, W) -> (the U-Net's residual, the injected
        noise texture x gain or None), each (B, out_channels, H, W), high band only if set."""
        h = self.stem(F.pixel_unshuffle(x, self.spec.shuffle))
        skips = []
        for down in self.down:
            skips.append(h)
            h = down(h)
        for up in self.up:
            skip = skips.pop()
            h = up(torch.cat([F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip], 1))
        r = F.pixel_shuffle(self.head(h), self.spec.shuffle)
        c, k = self.spec.out_channels, self.spec.noise_channels
        detail = None
        if self.inject:
            texture = self.texture(x[:, self.spec.in_channels:])                   # (B, k, H, W)
            detail = (r[:, c:].view(x.shape[0], k, c, *x.shape[-2:]) * texture[:, :, None]).sum(1)
            r = r[:, :c]
        if self.spec.high_pass_sigma > 0:
            r = r - gaussian_blur(r, self.spec.high_pass_sigma)
            detail = None if detail is None else detail - gaussian_blur(detail, self.spec.high_pass_sigma)
        return r, detail

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, in_channels + noise_channels, H, W) -> residual (B, out_channels, H, W)."""
        r, detail = self.residual_parts(x)
        return r if detail is None else r + detail

    def forward(self, x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        return base + self.residual(x)

    def to_arrays(self) -> ArrayGenerator:
        """The spec and weights as float32 arrays (what the networks folder stores)."""
        return ArrayGenerator(self.spec, {k: v.detach().cpu().float().numpy().copy() for k, v in self.state_dict().items()})

    @classmethod
    def from_arrays(cls, arrays: ArrayGenerator) -> "Generator":
        """The torch module of stored weights, in eval mode."""
        net = cls(arrays.spec)
        net.load_state_dict({k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in arrays.weights.items()})
        return net.eval()


class Discriminator(nn.Module):
    """pix2pix's PatchGAN: one real/fake logit per overlapping patch of (condition, image),
    here also shown the image's difference from the fitted map, amplified: real and refined
    patches differ only in fine detail a few thousandths of the signal, which a critic at
    pix2pix's scale did not pick up within CPU budgets (its loss stayed at ln 2)."""

    residual_gain = 10.0

    def __init__(self, spec: DiscriminatorSpec):
        super().__init__()
        self.spec = spec
        layers: list[nn.Module] = []
        c_in, c = spec.in_channels, spec.width
        for i in range(spec.layers):
            layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), _act()]
            c_in, c = c, min(2 * c, 8 * spec.width)
        layers += [nn.Conv2d(c_in, c_in, 4, padding=1), _act(), nn.Conv2d(c_in, 1, 4, padding=1)]
        self.net = nn.Sequential(*layers)

    def forward(self, condition: torch.Tensor, image: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([condition, image, self.residual_gain * (image - base)], 1))


# the two networks of refine-maps: input / output channels
# (one noise channel, shared by both at inference. The albedo net writes only the band below
# 2 texels at 1024 (pores, hairs; half a texel of the bases' 256 fit): the training CLI scales it with the
# maps' resolution. The normal net may change every band: its L1 lowers the fit's error.)
ALBEDO_SPEC = GeneratorSpec(in_channels=3, out_channels=3, noise_channels=1, high_pass_sigma=2.0, noise_kernel=7)
NORMAL_SPEC = GeneratorSpec(in_channels=6, out_channels=3, noise_channels=1, high_pass_sigma=0.0, noise_kernel=7)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of every channel of x (B, C, H, W), edges reflected
    (radius 3 sigma; x must be larger than that)."""
    radius = max(1, int(np.ceil(3 * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    x = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(F.pad(x, (0, 0, radius, radius), mode="reflect"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def normalise_normals(n: torch.Tensor) -> torch.Tensor:
    """Unit length along the channel axis (dim 1)."""
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)


def n_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
