"""Loss terms of the RGB-D optimisation (paper Eq. 2), each a plain function over tensors.

Units (so that weights mean something): colour in linear RGB [0, 1], depth in millimetres,
landmarks in pixels of a 300-pixel crop, coefficients in standard deviations.
"""

from __future__ import annotations

import torch


def photometric(rendered: torch.Tensor, observed: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """l2,1 photometric loss: weighted mean over pixels of the per-pixel L2 norm of the colour
    residual. rendered, observed: (M, 3); weight: (M,) (0 outside the mask)."""
    r = (rendered - observed).square().sum(-1).add(1e-12).sqrt()
    return (r * weight).sum() / weight.sum().clamp_min(1.0)


def truncated_depth(rendered_m: torch.Tensor, observed_m: torch.Tensor, weight: torch.Tensor,
                    clip_mm2: torch.Tensor, norm: str = "l2", scale: torch.Tensor | None = None) -> torch.Tensor:
    """Truncated depth error: mean over valid pixels of min((dz in mm)^2, clip) (``l2``, the
    paper's), or of min(sqrt(dz^2 + 0.1^2), sqrt(clip)) (``l1``: a smooth |dz| in mm, which
    lets a little unrepresentable surface detail pull the fit less than squares do).

    rendered_m, observed_m: (M,) metres; weight: (M,) 0 where the input has no depth or the
    pixel is outside the face; clip_mm2: (M,) per-pixel (per-view) clip. Beyond the clip a
    pixel contributes a constant (no gradient): holes, hair and background do not pull.
    scale: (M,) per-pixel (per-view) MAP factor of the estimated depth noise (None: 1); the
    mean is still over ``weight``, so a noisy view counts less, not its pixels more.
    """
    e = ((rendered_m - observed_m) * 1e3).square()
    if norm == "l1":
        e, clip_mm2 = (e + 0.01).sqrt(), clip_mm2.sqrt()
    w = weight if scale is None else weight * scale
    return (torch.minimum(e, clip_mm2) * w).sum() / weight.sum().clamp_min(1.0)


def landmarks(projected: torch.Tensor, detected: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean squared 2D landmark distance: sum_j w_j |f_j - p_j|^2 / sum_j w_j.
    projected, detected: (L, 2) pixels (in 300-pixel crop units); weight (L,)."""
    return ((projected - detected).square().sum(-1) * weight).sum() / weight.sum().clamp_min(1e-12)


def identity(embed_render: torch.Tensor, embed_input: torch.Tensor) -> torch.Tensor:
    """||psi(I) - psi(R)||^2 of L2-normalised embeddings (B, D) = 2 (1 - cos), averaged."""
    return (embed_render - embed_input).square().sum(-1).mean()


def ridge(coeffs: torch.Tensor) -> torch.Tensor:
    """Squared norm of coefficients in units of one standard deviation (Gaussian prior)."""
    return coeffs.square().sum()
