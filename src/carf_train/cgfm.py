"""CGFM, the classifier-guidance baseline: a success/failure classifier p_phi(success | x_t, t, obs)
on noisy chunks, trained on trajectory-level labels, whose gradient steers the velocity field.

Training: on the same (x0, t) draw as the flow loss, the classifier sees x_t = (1 - t) x0 + t x1
and predicts whether x1's episode succeeded (binary cross-entropy). The velocity network itself is
trained on all chunks (the all-data loss).

Guidance: on the straight path with x0 ~ N(0, I), E[x0 | x_t] = -(1 - t) grad log p_t(x_t) (Tweedie),
so the marginal velocity is u_t(x) = (x + (1 - t) grad log p_t(x)) / t. Conditioning on success adds
grad log p(success | x_t) to the score, hence::

    v_guided(x, t, obs) = v_theta(x, t, obs) + s * (1 - t) / max(t, t_min) * grad_x log p_phi(success | x, t, obs)

with s the guidance scale (s = 1 is exact conditioning for a perfect classifier) and t_min keeping
the factor finite at the first Euler step, where x is pure noise.
"""

from __future__ import annotations

import torch
from torch import nn

from carf_train.policy import VelocityFn, time_embedding

GUIDANCE_T_MIN = 0.1  # (1 - t) / t is at most 9


class ChunkClassifier(nn.Module):
    """logit of p(success | x_t, t, obs): an MLP over [flattened x_t, time features, obs]."""

    def __init__(self, action_dim: int, horizon: int, obs_dim: int, hidden: int = 128, time_embed: int = 32):
        super().__init__()
        self.time_embed = time_embed
        self.net = nn.Sequential(
            nn.Linear(horizon * action_dim + time_embed + obs_dim, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x_t.flatten(1), time_embedding(t, self.time_embed), obs], dim=1)).squeeze(1)


def classifier_loss(logits: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of the trajectory-level label."""
    return nn.functional.binary_cross_entropy_with_logits(logits, success)


def guided_velocity(velocity: VelocityFn, classifier: ChunkClassifier, scale: float,
                    t_min: float = GUIDANCE_T_MIN) -> VelocityFn:
    """The guided field v + s (1 - t)/max(t, t_min) grad_x log sigma(classifier(x, t, obs)) (module docstring)."""

    def v(x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        base = velocity(x, t, obs)
        if scale == 0:
            return base
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            log_p = nn.functional.logsigmoid(classifier(xg, t, obs)).sum()  # chunks are independent: sum
            (grad,) = torch.autograd.grad(log_p, xg)
        factor = ((1 - t) / t.clamp(min=t_min)).view(-1, *([1] * (x.dim() - 1)))
        return base + scale * factor * grad

    return v
