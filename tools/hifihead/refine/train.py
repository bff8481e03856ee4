"""Time-budgeted pix2pix training of the albedo and normal refinement networks.

Losses (the paper's, over the face region only): albedo net L1 x 100 + GAN + total
variation x 0.001; normal net L1 x 100 + GAN + cosine distance x 0.001. GAN: pix2pix's
conditional PatchGAN with the binary cross-entropy of logits, patch logits weighted by the
face mask, weighted per network (0: no critic). Added (docs/refine.md): a detail-statistics
term (``detail_loss``) on the band-pass energy (difference-of-Gaussians bands) of the output
and of the truth, over the batch and per cell: it asks for as much pore / hair detail as the
truth has, where it has it, without asking for it at the same texels (which no network can
know from the fit); the generators read a noise channel to draw it from, and L1 does not
see what they draw from the noise. The normal net sees the albedo net's
(detached) output and the same noise, as at inference.

Data: augmented heads (``augment.augmented_head``) degraded by the regional fit
(``degrade``) are cut into face patches (``patches.PatchBank``); a new head replaces the
oldest patches. A run of fixed length (``max_steps``) takes a new head every
``fixed_refresh_every`` steps, a schedule of steps only, so it is deterministic (seeded numpy
and torch, one thread count) on any machine as long as the wall-clock budget does not stop it
first. A budget-limited run (no ``max_steps``) takes one every ``refresh_every`` steps as long
as making heads (the regional fit of each costs seconds) stays under ``data_share`` of the
time: the heads' timing then decides, and runs differ.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch.nn import functional as F

from . import patches as P
from .augment import AugmentSettings, MapStore, augmented_head
from .degrade import Degradation
from .networks import (ALBEDO_SPEC, NORMAL_SPEC, Discriminator, DiscriminatorSpec, Generator, GeneratorSpec,
                       gaussian_blur, normalise_normals)



@dataclass(frozen=True)
class TrainSettings:
    budget_s: float = 600.0           # wall clock for everything (data + steps)
    max_steps: int | None = None      # stop here too (reproducible length)
    patch: int = 96
    batch: int = 6
    lr: float = 5e-4                  # pix2pix's 2e-4 moves too little in a few hundred steps
    betas: tuple[float, float] = (0.5, 0.999)
    w_l1: float = 100.0
    w_gan_albedo: float = 0.0         # the paper's 1: a critic did nothing or over-sharpened here
    w_gan_normal: float = 0.0         # (docs/refine.md); the detail term does its job
    w_tv: float = 1e-3
    w_cos: float = 1e-3
    w_detail_albedo: float = 1.0      # detail-statistics term (albedo, per sRGB channel)
    w_detail_normal: float = 0.0      # ... of the normals' x, y components
    detail_sigmas: tuple[float, ...] = (1.0, 2.0)   # DoG bands: x - G(1), G(1) - G(2) (texels)
    detail_cell: int = 16             # texels of a cell whose band energy is matched
    detail_scale: float = 1.0         # target band std = this x the truth's (drawn detail is not the
                                      # truth's: each unit of it costs PSNR, see docs/refine.md)
    bank: int = 384                   # patches held
    patches_per_head: int = 48
    refresh_every: int = 6            # budget-limited runs: steps between new augmented heads ...
    data_share: float = 0.35          # ... while making heads has taken less than this share of the time
    fixed_refresh_every: int = 16     # runs of max_steps: steps between new heads, whatever the time
                                      # (about the heads the time share gave: 13 in 200 steps)
    seed: int = 0
    threads: int = 1                  # 2 threads on a loaded 2-core machine run ~10x slower (spinning)
    log_every: int = 10
    albedo_net: GeneratorSpec = ALBEDO_SPEC
    normal_net: GeneratorSpec = NORMAL_SPEC
    discriminator_width: int = 16
    discriminator_layers: int = 3
    augment: AugmentSettings = field(default_factory=AugmentSettings)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        d["detail_sigmas"] = list(self.detail_sigmas)
        return d


def settings_for(resolution: int, **overrides) -> TrainSettings:
    """The default settings for maps of ``resolution``: the high-pass of the networks, the
    detail bands and window are in texels, set for 1024 and scaled with the resolution
    (pores cover twice the texels at 2048)."""
    f = resolution / 1024
    base = TrainSettings()
    return TrainSettings(**{
        "albedo_net": replace(base.albedo_net, high_pass_sigma=base.albedo_net.high_pass_sigma * f),
        "normal_net": replace(base.normal_net, high_pass_sigma=base.normal_net.high_pass_sigma * f),
        "augment": replace(base.augment, color_keep_detail_px=base.augment.color_keep_detail_px * f),
        "detail_sigmas": tuple(x * f for x in base.detail_sigmas), "detail_cell": max(2, round(base.detail_cell * f)),
        **overrides})


@dataclass
class TrainResult:
    albedo: Generator
    normal: Generator
    history: list[dict]               # averaged losses every log_every steps
    steps: int
    heads_seen: int
    seconds: float
    data_seconds: float


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (B, C, H, W) over texels where mask (B, 1, H, W) is set."""
    return (x * mask).sum() / (mask.sum() * x.shape[1]).clamp_min(1.0)


def gan_loss(logits: torch.Tensor, real: bool, mask: torch.Tensor) -> torch.Tensor:
    """BCE of PatchGAN logits, each patch weighted by its share of face texels."""
    w = F.adaptive_avg_pool2d(mask, logits.shape[-2:])
    target = torch.ones_like(logits) if real else torch.zeros_like(logits)
    return (F.binary_cross_entropy_with_logits(logits, target, reduction="none") * w).sum() / w.sum().clamp_min(1e-6)


def tv_loss(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    dx = (x[..., :, 1:] - x[..., :, :-1]).abs() * mask[..., :, 1:] * mask[..., :, :-1]
    dy = (x[..., 1:, :] - x[..., :-1, :]).abs() * mask[..., 1:, :] * mask[..., :-1, :]
    return (dx.sum() + dy.sum()) / (mask.sum() * x.shape[1]).clamp_min(1.0)


def erode(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """mask (B, 1, H, W) in {0, 1} eroded by a (2 radius + 1)^2 square."""
    return -F.max_pool2d(-mask, 2 * radius + 1, stride=1, padding=radius)


def _bands(x: torch.Tensor, sigmas: tuple[float, ...]) -> list[torch.Tensor]:
    """Difference-of-Gaussians bands of x (B, C, H, W): x - G(s1), G(s1) - G(s2), ..."""
    levels = [x] + [gaussian_blur(x, s) for s in sigmas]
    return [a - b for a, b in zip(levels[:-1], levels[1:])]


def detail_loss(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor, sigmas: tuple[float, ...],
                cell: int, scale: float = 1.0) -> torch.Tensor:
    """Detail statistics, not detail placement, per DoG band (mean over bands) over the face
    (eroded by the bands' reach: the chart's padding is not skin), two terms:
    - |log(energy of pred / (scale^2 x energy of truth))| over the whole batch: the amount
      of detail (the detail ratio's own measure; a term per cell alone, an L1, settles at
      the median cell and draws far too little where the truth is richest);
    - mean over cells of cell x cell texels (stride cell / 2) of |band std of pred - scale x
      that of truth|: where the detail goes (brows and stubble, not the cheek)."""
    inner = erode(mask, int(np.ceil(2 * max(sigmas))))
    inside = (F.avg_pool2d(inner, cell, stride=max(1, cell // 2)) > 0.99).float()
    total = pred.new_zeros(())
    for bp, bt in zip(_bands(pred, sigmas), _bands(truth, sigmas)):
        ep, et = bp ** 2, bt ** 2
        total = total + (torch.log((ep * inner).sum() + 1e-12) - torch.log(scale ** 2 * (et * inner).sum() + 1e-12)).abs()
        # (the floor is far below skin detail, std ~1e-3: a larger one flattens the gradient there)
        sp, st = (torch.sqrt(F.avg_pool2d(e, cell, stride=max(1, cell // 2)) + 1e-12) for e in (ep, et))
        total = total + masked_mean((sp - scale * st).abs(), inside)
    return total / len(sigmas)


def cosine_loss(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return masked_mean(1 - F.cosine_similarity(pred, truth, dim=1, eps=1e-6)[:, None], mask)


class _Pair:
    """One generator with its discriminator and optimisers."""

    def __init__(self, spec: GeneratorSpec, settings: TrainSettings, w_gan: float, detail_term: bool):
        self.g = Generator(spec)
        self.w_gan, self.detail_term = w_gan, detail_term
        self.opt_g = torch.optim.Adam(self.g.parameters(), lr=settings.lr, betas=settings.betas)
        self.d = Discriminator(DiscriminatorSpec(spec.in_channels + 2 * spec.out_channels, settings.discriminator_width,
                                                 settings.discriminator_layers)) if w_gan > 0 else None
        if self.d is not None:
            self.opt_d = torch.optim.Adam(self.d.parameters(), lr=settings.lr, betas=settings.betas)

    def step(self, x: torch.Tensor, noise: torch.Tensor, base: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor,
             extra: Callable[[torch.Tensor], dict[str, torch.Tensor]], s: TrainSettings,
             post: Callable[[torch.Tensor], torch.Tensor] = lambda t: t) -> tuple[torch.Tensor, dict]:
        """One step on condition x (B, C_in, S, S) with noise (B, C_noise, S, S); the critic
        sees the condition only. ``extra(pred)`` gives the weighted further loss terms."""
        smooth, detail = self.g.residual_parts(torch.cat([x, noise], 1) if self.g.spec.noise_channels else x)
        pred = post(base + smooth + (0 if detail is None else detail))
        # the drawn detail answers to the detail term only: L1 would shrink it to nothing (it
        # cannot be at the truth's texels), so L1 sees it as a constant
        pred_l1 = pred if detail is None or not self.detail_term else post(base + smooth + detail.detach())
        row = {}
        if self.d is not None:
            # discriminator: real (x, truth) vs fake (x, pred)
            self.opt_d.zero_grad(set_to_none=True)
            d_loss = 0.5 * (gan_loss(self.d(x, truth, base), True, mask)
                            + gan_loss(self.d(x, pred.detach(), base), False, mask))
            d_loss.backward()
            self.opt_d.step()
            row["d"] = d_loss.item()
        # generator
        self.opt_g.zero_grad(set_to_none=True)
        l1 = masked_mean((pred_l1 - truth).abs(), mask)
        terms = extra(pred)
        if self.d is not None:
            terms["gan"] = self.w_gan * gan_loss(self.d(x, pred, base), True, mask)
        loss = s.w_l1 * l1 + sum(terms.values())
        loss.backward()
        self.opt_g.step()
        return pred.detach(), {"l1": l1.item(), **{k: v.item() for k, v in terms.items()}, **row}


def _refresh(s: TrainSettings, step: int, data_s: float, elapsed_s: float) -> bool:
    """Whether a new augmented head enters the bank before ``step`` (module docstring)."""
    if s.max_steps is not None:
        return step % s.fixed_refresh_every == 0
    return step % s.refresh_every == 0 and data_s < s.data_share * elapsed_s


def train(store: MapStore, regions: np.ndarray, face: np.ndarray, degrade: Degradation,
          settings: TrainSettings = TrainSettings(),
          report: Callable[[dict], None] = lambda row: None) -> TrainResult:
    """Train both networks on augmented, degraded heads of ``store`` (maps at face.shape).

    regions: (K, R, R) soft region weights for region replacement; face: (R, R) bool loss mask.
    """
    s = settings
    t0 = time.perf_counter()
    torch.manual_seed(s.seed)
    torch.set_num_threads(s.threads)
    rng = np.random.default_rng(s.seed)
    albedo = _Pair(s.albedo_net, s, s.w_gan_albedo, s.w_detail_albedo > 0)
    normal = _Pair(s.normal_net, s, s.w_gan_normal, s.w_detail_normal > 0)
    n_noise = max(s.albedo_net.noise_channels, s.normal_net.noise_channels)
    bank = P.PatchBank(s.bank, s.patch)
    data_s, heads, step, history, acc = 0.0, 0, 0, [], []

    def add_head() -> None:
        nonlocal data_s, heads
        t = time.perf_counter()
        true_a, true_n, _ = augmented_head(store, regions, face, rng, s.augment)
        fit_a, fit_n = degrade(true_a, true_n, rng)
        bank.add(P.stack_maps(fit_a, fit_n, true_a, true_n, face), P.patch_corners(face, s.patch, s.patches_per_head, rng))
        heads += 1
        data_s += time.perf_counter() - t

    while bank.filled < min(s.bank, 2 * s.patches_per_head):
        add_head()
    while time.perf_counter() - t0 < s.budget_s and (s.max_steps is None or step < s.max_steps):
        if step and _refresh(s, step, data_s, time.perf_counter() - t0):
            add_head()
        b = torch.from_numpy(bank.batch(s.batch, rng))
        mask = b[:, P.MASK]
        fit_a, fit_n, true_a, true_n = b[:, P.FIT_ALBEDO], b[:, P.FIT_NORMAL], b[:, P.TRUE_ALBEDO], b[:, P.TRUE_NORMAL]
        # one noise map for both networks, as at inference
        noise = torch.randn(len(b), n_noise, s.patch, s.patch)

        def albedo_terms(p):
            terms = {"tv": s.w_tv * tv_loss(p, mask)}
            if s.w_detail_albedo > 0:
                # per channel: skin detail is red-heavy (pores, hairs darken red 2x, blue 1/4 as
                # much as green); grey detail of the right luminance costs blue and green PSNR
                terms["detail"] = s.w_detail_albedo * detail_loss(p, true_a, mask, s.detail_sigmas,
                                                                  s.detail_cell, s.detail_scale)
            return terms

        def normal_terms(p):
            terms = {"cos": s.w_cos * cosine_loss(p, true_n, mask)}
            if s.w_detail_normal > 0:
                terms["detail"] = s.w_detail_normal * detail_loss(p[:, :2], true_n[:, :2], mask, s.detail_sigmas,
                                                                  s.detail_cell, s.detail_scale)
            return terms

        pred_a, row_a = albedo.step(fit_a, noise[:, :s.albedo_net.noise_channels], fit_a, true_a, mask, albedo_terms, s)
        x_n = torch.cat([pred_a.clamp(0, 1), fit_n], 1)
        _, row_n = normal.step(x_n, noise[:, :s.normal_net.noise_channels], fit_n, true_n, mask, normal_terms, s,
                               post=normalise_normals)
        acc.append({**{f"albedo_{k}": v for k, v in row_a.items()}, **{f"normal_{k}": v for k, v in row_n.items()}})
        step += 1
        if step % s.log_every == 0:
            row = {"step": step, "seconds": round(time.perf_counter() - t0, 2), "heads": heads,
                   **{k: float(np.mean([a[k] for a in acc])) for k in acc[0]}}
            history.append(row)
            report(row)
            acc = []
    albedo.g.eval()
    normal.g.eval()
    return TrainResult(albedo.g, normal.g, history, step, heads, time.perf_counter() - t0, data_s)
