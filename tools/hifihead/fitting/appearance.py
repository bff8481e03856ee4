"""Albedo and lighting on a fixed geometry: the appearance half of optimize's geometry-first
schedule (``fitting.optimize.optimise_geometry_first``).

Once the Gauss-Newton depth fit has fixed the shape and every view's pose, each pixel's
triangle, barycentrics, normal and UV are constants, and the rendered colour is bilinear in
the albedo coefficients a and the view's SH light s:

    col_p = (m_p + G_p a) * (Y(n_p) s_v)        (per channel; m, G: the albedo model's mean and
                                                  modes sampled at the pixel's UV, Y: SH basis)

so the photometric term plus the albedo prior is minimised exactly by alternating linear
solves (``solve``): IRLS for the l2,1 norm (each pixel weighted by 1 / its residual, the
majoriser of |r|), the 9 x 3 SH of each view in closed form given a, then a given the light.
Every step lowers the objective (a majorise-minimise scheme). Adam then polishes (a, s) with
the whole objective, the identity network's term included (``colour`` is its differentiable
forward). Everything here is tensors in, tensors out; the caller renders.
"""

from __future__ import annotations

import torch


def irradiance(basis9: torch.Tensor, sh: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """(M, 9) SH basis of the pixels' unit normals, sorted by view with ``counts`` per view,
    and sh (B, 9, 3) -> (M, 3) irradiance: one (m, 9) x (9, 3) product per view."""
    return torch.cat([blk @ sh[b] for b, blk in enumerate(torch.split(basis9, counts)) if len(blk)])


def albedo(mean_px: torch.Tensor, basis_px: torch.Tensor | None, a: torch.Tensor) -> torch.Tensor:
    """(M, 3) pixel albedo: mean_px (M, 3) + basis_px (M, 3, K) a (K,)."""
    if basis_px is None or a.numel() == 0:
        return mean_px
    return mean_px + basis_px @ a


def colour(mean_px, basis_px, a, basis9, sh, counts) -> torch.Tensor:
    """(M, 3) linear rendered colour of the pixels (differentiable in a and sh)."""
    return albedo(mean_px, basis_px, a) * irradiance(basis9, sh, counts)


def objective(col: torch.Tensor, obs: torch.Tensor, weight: torch.Tensor, a: torch.Tensor,
              w_rgb: float, w_alb: float) -> torch.Tensor:
    """w_rgb x the l2,1 photometric loss (``losses.photometric``) + w_alb |a|^2."""
    from . import losses as Lo

    out = w_rgb * Lo.photometric(col, obs, weight)
    return out + w_alb * Lo.ridge(a) if a.numel() else out


@torch.no_grad()
def solve(mean_px: torch.Tensor, basis_px: torch.Tensor | None, a: torch.Tensor, basis9: torch.Tensor,
          sh: torch.Tensor, counts: list[int], obs: torch.Tensor, weight: torch.Tensor, w_rgb: float,
          w_alb: float, iterations: int = 4, floor: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor, list[float]]:
    """Alternating IRLS of the photometric term + albedo prior over the albedo coefficients a
    (K,) and the views' light sh (B, 9, 3), from the given values; the pixels: mean_px (M, 3),
    basis_px (M, 3, K) or None (a fixed albedo: light only), basis9 (M, 9), counts per view,
    obs (M, 3), weight (M,) (0 outside the photometric mask). ``floor``: residuals below it
    weigh as if they were this large (linear RGB; a perfect pixel must not dominate).
    Returns (a, sh, objective after each iteration)."""
    a, sh = a.clone(), sh.clone()
    total_w = float(weight.sum().clamp_min(1.0))
    history = []

    def irls_weights(col):
        r = (col - obs).square().sum(-1).sqrt()
        return weight / r.clamp_min(floor)

    for _ in range(max(0, iterations)):
        alb = albedo(mean_px, basis_px, a)
        omega = irls_weights(alb * irradiance(basis9, sh, counts))
        # light: per view and channel a weighted 9-parameter least squares in Y(n) * albedo
        for b, (Y, al, o, w) in enumerate(zip(*(torch.split(t, counts) for t in (basis9, alb, obs, omega)))):
            if len(Y) < 9 or float(w.sum()) <= 0:
                continue
            for c in range(3):
                X = Y * al[:, c:c + 1]                                        # (m, 9)
                A = (X * w[:, None]).T @ X
                rhs = (X * w[:, None]).T @ o[:, c]
                A = A.double() + 1e-9 * float(A.diagonal().mean().clamp_min(1e-12)) * torch.eye(9, dtype=torch.float64, device=A.device)
                sh[b, :, c] = torch.linalg.solve(A, rhs.double()).to(sh.dtype)
        if basis_px is not None and a.numel():
            irr = irradiance(basis9, sh, counts)
            omega = irls_weights(albedo(mean_px, basis_px, a) * irr) * (w_rgb / (2.0 * total_w))
            root = omega.sqrt()[:, None]
            G = (basis_px * (irr * root)[:, :, None]).reshape(-1, a.numel())   # (3M, K), rows x sqrt(omega)
            t = ((obs - irr * mean_px) * root).reshape(-1)
            A = G.T @ G
            rhs = G.T @ t
            del G
            A = A.double() + w_alb * torch.eye(a.numel(), dtype=torch.float64, device=A.device)
            a = torch.linalg.solve(A, rhs.double()).to(a.dtype)
        history.append(float(objective(colour(mean_px, basis_px, a, basis9, sh, counts), obs, weight, a, w_rgb, w_alb)))
    return a, sh, history
