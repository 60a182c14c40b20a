"""The optimiser step of `carf train`: AdamW through torch's fused kernel and gradient clipping
through its ``_foreach`` kernels, the same footing as the EMA (``ema.py``, ``torch._foreach_lerp_``).

Why not ``torch.optim.AdamW``: every ``torch.optim`` optimiser imports ``torch._dynamo`` when it is
constructed (``Optimizer.add_param_group`` is wrapped by ``torch._disable_dynamo``, which imports it on
first call): about 1 s of each `carf train`'s start-up for a compiler carf never uses. And its default
CPU path (foreach) was a third of a training step (docs/method.md, "Measured"). ``FusedAdamW`` keeps the
moments itself and calls the kernel that ``torch.optim.AdamW(fused=True)`` calls, with the same state
(float32 step counters, zero-initialised moments), so its updates are bit-identical to that optimiser's
(``tests/test_optim.py``)::

    m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2,   theta <- theta (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps)

with m_hat = m / (1 - b1^k), v_hat = v / (1 - b2^k) after the k-th step (decoupled weight decay).

``clip_grad_norm`` is ``torch.nn.utils.clip_grad_norm_``'s foreach path written out: the total L2 norm
of all gradients, and every gradient scaled by min(1, max_norm / (norm + 1e-6)).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class FusedAdamW:
    """AdamW over ``params`` with torch's fused CPU/GPU kernel (``torch._fused_adamw_``).

    A parameter whose gradient is None at a step is skipped and its step counter stays, as in torch.optim."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float, weight_decay: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = [p for p in params if p.requires_grad]
        self.lr, self.weight_decay, self.betas, self.eps = lr, weight_decay, betas, eps
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        steps = [self.steps[i] for i in live]
        torch._foreach_add_(steps, 1)
        torch._fused_adamw_([self.params[i] for i in live], [self.params[i].grad for i in live],
                            [self.exp_avgs[i] for i in live], [self.exp_avg_sqs[i] for i in live], [], steps,
                            lr=self.lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=self.weight_decay,
                            eps=self.eps, amsgrad=False, maximize=False)


@torch.no_grad()
def clip_grad_norm(params: Iterable[nn.Parameter], max_norm: float) -> torch.Tensor:
    """Scale the gradients so that their total L2 norm is at most ``max_norm``; returns the norm before."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.tensor(0.0)
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total + 1e-6), max=1.0))
    return total
