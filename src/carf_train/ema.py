"""Exponential moving average of a model's weights (the weights `carf eval` runs).

    theta_ema <- d theta_ema + (1 - d) theta,   d = min(decay, (1 + n) / (10 + n))

after the n-th optimiser step: the warm-up keeps the average from being dominated by the random
initial weights in short runs (a few hundred steps)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        ema = list(self.model.parameters())
        cur = list(model.parameters())
        torch._foreach_lerp_(ema, cur, 1.0 - d)  # ema + (1 - d)(cur - ema) = d ema + (1 - d) cur
        buffers = list(self.model.buffers())
        if buffers:
            torch._foreach_copy_(buffers, list(model.buffers()))
