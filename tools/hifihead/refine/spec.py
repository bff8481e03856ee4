"""The refinement generator's architecture, shared by its torch module (``networks``, training
and GPU inference) and its numpy forward pass (``forward``, CPU inference without torch)."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class GeneratorSpec:
    in_channels: int
    out_channels: int
    width: int = 24           # channels of the first U-Net level, doubled per level (capped)
    levels: int = 3           # stride-2 steps below the first level
    max_width: int = 64
    shuffle: int = 4          # the U-Net's first level runs at 1 / shuffle of the resolution
    noise_channels: int = 0   # per-texel N(0, 1) channels read after the in_channels
    high_pass_sigma: float = 0.0  # > 0: out = base + (r - Gaussian(r, sigma)) (texels)
    noise_kernel: int = 0     # > 0 (odd): full-resolution noise injection (texture filter size)

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def widths(self) -> list[int]:
        """Channels of each U-Net level, first to deepest."""
        return [min(self.width * 2 ** i, self.max_width) for i in range(self.levels + 1)]

    @property
    def multiple(self) -> int:
        """What the height and width of an input must be a multiple of."""
        return self.shuffle * 2 ** self.levels

    @property
    def injects_noise(self) -> bool:
        return self.noise_channels > 0 and self.noise_kernel > 0
