"""Adam with a step learning-rate decay, in a few lines of torch.

The same update as ``torch.optim.Adam`` (single-tensor path, no weight decay or amsgrad) with
``StepLR``'s schedule, without their cost: constructing a ``torch.optim`` optimizer imports
``torch._dynamo`` (measured 1.2 CPU s, 3 s under a profiler; more than the whole appearance
phase of ``fitting.optimize``).
"""

from __future__ import annotations

import torch


class Adam:
    """groups: list of {"params": [tensors], "lr": float}; the learning rate of step i
    (0-based) is lr x gamma ** (i // decay_every) (``decay_every`` 0: constant)."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 gamma: float = 1.0, decay_every: int = 0):
        self.groups = [{"params": list(g["params"]), "lr": float(g["lr"])} for g in groups]
        self.b1, self.b2 = betas
        self.eps, self.gamma, self.decay_every = eps, gamma, decay_every
        self.t = 0
        self.state = {id(q): (torch.zeros_like(q), torch.zeros_like(q)) for g in self.groups for q in g["params"]}

    @property
    def params(self) -> list[torch.Tensor]:
        return [q for g in self.groups for q in g["params"]]

    def zero_grad(self) -> None:
        for q in self.params:
            if q.grad is not None:
                q.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        decay = self.gamma ** (self.t // self.decay_every) if self.decay_every > 0 else 1.0
        self.t += 1
        c1, c2 = 1.0 - self.b1 ** self.t, (1.0 - self.b2 ** self.t) ** 0.5
        for g in self.groups:
            lr = g["lr"] * decay
            for q in g["params"]:
                if q.grad is None or q.numel() == 0:
                    continue
                m, v = self.state[id(q)]
                m.lerp_(q.grad, 1.0 - self.b1)
                v.mul_(self.b2).addcmul_(q.grad, q.grad, value=1.0 - self.b2)
                q.addcdiv_(m, (v.sqrt() / c2).add_(self.eps), value=-lr / c1)
