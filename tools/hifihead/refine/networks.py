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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class GeneratorSpec:
    in_channels: int
    out_channels: int
    width: int = 24           # channels of the first U-Net level, doubled per level (capped)
    levels: int = 3           # stride-2 steps below the first level
    max_width: int = 64
    shuffle: int = 4          # the U-Net's first level runs at 1 / shuffle of the resolution

    def to_dict(self) -> dict:
        return asdict(self)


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

    def __init__(self, spec: GeneratorSpec):
        super().__init__()
        self.spec = spec
        widths = [min(spec.width * 2 ** i, spec.max_width) for i in range(spec.levels + 1)]
        self.stem = nn.Sequential(nn.Conv2d(spec.shuffle ** 2 * spec.in_channels, widths[0], 3, padding=1), _act(),
                                  nn.Conv2d(widths[0], widths[0], 3, padding=1), _act())
        self.down = nn.ModuleList(
            nn.Sequential(nn.Conv2d(widths[i], widths[i + 1], 4, stride=2, padding=1), _act(),
                          nn.Conv2d(widths[i + 1], widths[i + 1], 3, padding=1), _act())
            for i in range(spec.levels))
        self.up = nn.ModuleList(
            nn.Sequential(nn.Conv2d(widths[i + 1] + widths[i], widths[i], 3, padding=1), _act())
            for i in reversed(range(spec.levels)))
        self.head = nn.Conv2d(widths[0], spec.shuffle ** 2 * spec.out_channels, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @property
    def multiple(self) -> int:
        return self.spec.shuffle * 2 ** self.spec.levels

    def residual(self, x: torch.Tensor) -> torch.Tensor:
        h = self.stem(F.pixel_unshuffle(x, self.spec.shuffle))
        skips = []
        for down in self.down:
            skips.append(h)
            h = down(h)
        for up in self.up:
            skip = skips.pop()
            h = up(torch.cat([F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip], 1))
        return F.pixel_shuffle(self.head(h), self.spec.shuffle)

    def forward(self, x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        return base + self.residual(x)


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
ALBEDO_SPEC = GeneratorSpec(in_channels=3, out_channels=3)
NORMAL_SPEC = GeneratorSpec(in_channels=6, out_channels=3)


def normalise_normals(n: torch.Tensor) -> torch.Tensor:
    """Unit length along the channel axis (dim 1)."""
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)


def n_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
