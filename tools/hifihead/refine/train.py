"""Time-budgeted pix2pix training of the albedo and normal refinement networks.

Losses (the paper's, over the face region only): albedo net L1 x 100 + GAN x 1 + total
variation x 0.001; normal net L1 x 100 + GAN x 1 + cosine distance x 0.001. GAN: pix2pix's
conditional PatchGAN with the binary cross-entropy of logits, patch logits weighted by the
face mask. The normal net sees the albedo net's (detached) output, as at inference.

Data: augmented heads (``augment.augmented_head``) degraded by the regional fit
(``degrade``) are cut into face patches (``patches.PatchBank``); a new head replaces the
oldest patches every ``refresh_every`` steps, as long as making heads (the regional fit of
each costs seconds) stays under ``data_share`` of the time. Deterministic for a given number
of steps with ``data_share`` 1 (seeded numpy and torch, one thread count); otherwise the
heads' timing, and a wall-clock budget, make runs differ.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch.nn import functional as F

from . import patches as P
from .augment import AugmentSettings, MapStore, augmented_head
from .degrade import Degradation
from .networks import (ALBEDO_SPEC, NORMAL_SPEC, Discriminator, DiscriminatorSpec, Generator, GeneratorSpec,
                       normalise_normals)


@dataclass(frozen=True)
class TrainSettings:
    budget_s: float = 600.0           # wall clock for everything (data + steps)
    max_steps: int | None = None      # stop here too (reproducible length)
    patch: int = 96
    batch: int = 6
    lr: float = 2e-4
    betas: tuple[float, float] = (0.5, 0.999)
    w_l1: float = 100.0
    w_gan: float = 1.0
    w_tv: float = 1e-3
    w_cos: float = 1e-3
    bank: int = 384                   # patches held
    patches_per_head: int = 48
    refresh_every: int = 6            # steps between new augmented heads ...
    data_share: float = 0.35          # ... while making heads has taken less than this share of the time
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
        return d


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


def cosine_loss(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return masked_mean(1 - F.cosine_similarity(pred, truth, dim=1, eps=1e-6)[:, None], mask)


class _Pair:
    """One generator with its discriminator and optimisers."""

    def __init__(self, spec: GeneratorSpec, settings: TrainSettings):
        self.g = Generator(spec)
        self.d = Discriminator(DiscriminatorSpec(spec.in_channels + 2 * spec.out_channels, settings.discriminator_width,
                                                 settings.discriminator_layers))
        self.opt_g = torch.optim.Adam(self.g.parameters(), lr=settings.lr, betas=settings.betas)
        self.opt_d = torch.optim.Adam(self.d.parameters(), lr=settings.lr, betas=settings.betas)

    def step(self, x: torch.Tensor, base: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor,
             extra: Callable[[torch.Tensor], tuple[str, torch.Tensor]], s: TrainSettings,
             post: Callable[[torch.Tensor], torch.Tensor] = lambda t: t) -> tuple[torch.Tensor, dict]:
        pred = post(self.g(x, base))
        # discriminator: real (x, truth) vs fake (x, pred)
        self.opt_d.zero_grad(set_to_none=True)
        d_loss = 0.5 * (gan_loss(self.d(x, truth, base), True, mask)
                        + gan_loss(self.d(x, pred.detach(), base), False, mask))
        d_loss.backward()
        self.opt_d.step()
        # generator
        self.opt_g.zero_grad(set_to_none=True)
        l1 = masked_mean((pred - truth).abs(), mask)
        adv = gan_loss(self.d(x, pred, base), True, mask)
        name, reg = extra(pred)
        loss = s.w_l1 * l1 + s.w_gan * adv + reg
        loss.backward()
        self.opt_g.step()
        return pred.detach(), {"l1": l1.item(), "gan": adv.item(), name: reg.item(), "d": d_loss.item()}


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
    albedo, normal = _Pair(s.albedo_net, s), _Pair(s.normal_net, s)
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
        if step and step % s.refresh_every == 0 and data_s < s.data_share * (time.perf_counter() - t0):
            add_head()
        b = torch.from_numpy(bank.batch(s.batch, rng))
        mask = b[:, P.MASK]
        fit_a, fit_n, true_a, true_n = b[:, P.FIT_ALBEDO], b[:, P.FIT_NORMAL], b[:, P.TRUE_ALBEDO], b[:, P.TRUE_NORMAL]
        pred_a, row_a = albedo.step(fit_a, fit_a, true_a, mask, lambda p: ("tv", s.w_tv * tv_loss(p, mask)), s)
        x_n = torch.cat([pred_a.clamp(0, 1), fit_n], 1)
        _, row_n = normal.step(x_n, fit_n, true_n, mask, lambda p: ("cos", s.w_cos * cosine_loss(p, true_n, mask)), s,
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
