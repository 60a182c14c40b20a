"""The flow-matching policy: a velocity network v_theta(x_t, t, obs), the Euler sampler and
receding-horizon execution.

Flow matching on the straight path (rectified flow / conditional OT), for an action chunk x1
(H x action_dim, normalised) and Gaussian noise x0 ~ N(0, I)::

    x_t = (1 - t) x0 + t x1,        v*(x_t, t) = dx_t/dt = x1 - x0,     t ~ U(0, 1)

The network regresses v*; sampling integrates dx/dt = v_theta(x, t, obs) from t = 0 (noise) to
t = 1 (a chunk) with ``steps`` Euler steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of the flow time t in [0, 1]: [sin(w_k t), cos(w_k t)], w_k = 1000^(k/(dim/2 - 1)),
    k = 0 .. dim/2 - 1 (``dim`` even).

    Frequencies span 1 .. 1000 on a log scale so both coarse and fine changes of t are visible."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=t.device, dtype=t.dtype))
    angles = t[:, None] * freqs[None, :]
    return torch.cat([angles.sin(), angles.cos()], dim=1)


class FiLMBlock(nn.Module):
    """h + W2 SiLU(FiLM(LN(W1 h), c)),  FiLM(z, c) = z * (1 + gamma(c)) + beta(c)."""

    def __init__(self, hidden: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.fc1 = nn.Linear(hidden, hidden)
        self.film = nn.Linear(cond, 2 * hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        nn.init.zeros_(self.film.weight)  # start as the identity modulation
        nn.init.zeros_(self.film.bias)

    def forward(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(c).chunk(2, dim=1)
        z = self.fc1(self.norm(h)) * (1 + gamma) + beta
        return h + self.fc2(nn.functional.silu(z))


class VelocityNet(nn.Module):
    """v_theta(x_t, t, obs): an MLP over the flattened chunk, FiLM-conditioned on (obs, t).

    Sized for a 2-core CPU: hidden 256 x 3 blocks is ~0.9 M parameters for pick_lift (H=16, 4-D
    actions, 2 x 14-D states), ~8 ms per AdamW step of batch 64 on one core."""

    def __init__(self, action_dim: int, horizon: int, obs_dim: int, hidden: int = 256, blocks: int = 3,
                 time_embed: int = 32):
        super().__init__()
        self.action_dim, self.horizon, self.obs_dim, self.time_embed = action_dim, horizon, obs_dim, time_embed
        cond = hidden
        self.cond = nn.Sequential(nn.Linear(obs_dim + time_embed, cond), nn.SiLU(), nn.Linear(cond, cond), nn.SiLU())
        self.inp = nn.Linear(horizon * action_dim, hidden)
        self.blocks = nn.ModuleList([FiLMBlock(hidden, cond) for _ in range(blocks)])
        self.out_norm = nn.LayerNorm(hidden)
        self.out = nn.Linear(hidden, horizon * action_dim)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        c = self.cond(torch.cat([obs, time_embedding(t, self.time_embed)], dim=1))
        h = self.inp(x_t.flatten(1))
        for block in self.blocks:
            h = block(h, c)
        return self.out(self.out_norm(h)).view_as(x_t)


VelocityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def flow_path(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x_t = (1 - t) x0 + t x1 and its target velocity v* = x1 - x0 (t broadcast over chunk dims)."""
    tt = t.view(-1, *([1] * (x1.dim() - 1)))
    return (1 - tt) * x0 + tt * x1, x1 - x0


@torch.no_grad()
def euler_sample(velocity: VelocityFn, obs: torch.Tensor, shape: tuple[int, ...], steps: int = 10,
                 generator: torch.Generator | None = None, x0: torch.Tensor | None = None) -> torch.Tensor:
    """Integrate dx/dt = v(x, t, obs) from x(0) ~ N(0, I) to t = 1:  x_{k+1} = x_k + dt v(x_k, k dt), dt = 1/steps."""
    x = torch.randn((obs.shape[0], *shape), generator=generator, dtype=obs.dtype) if x0 is None else x0.clone()
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((obs.shape[0],), k * dt, dtype=obs.dtype)
        x = x + dt * velocity(x, t, obs)
    return x


class RecedingHorizon:
    """Receding-horizon execution over a batch of environments.

    Keeps the last ``n_obs`` states of each environment and a queue of planned actions; when the
    queue is empty it samples a new H-step chunk for all environments at once and executes its first
    ``n_action_steps`` actions, then re-plans. ``plan(obs_history) -> (E, H, action_dim)`` maps raw
    state histories to raw actions (normalisation is the planner's business). A camera policy also
    passes each step's frames, {camera: (E, 3, S, S) uint8}, to ``reset`` and ``act``: their last
    ``n_obs`` are kept the same way and the planner is called as ``plan(obs_history, image_history)``
    with {camera: (E, n_obs, 3, S, S)}."""

    def __init__(self, plan: Callable[[torch.Tensor], torch.Tensor], n_obs: int, n_action_steps: int):
        self.plan, self.n_obs, self.n_action_steps = plan, n_obs, n_action_steps
        self.history: torch.Tensor | None = None
        self.images: dict[str, torch.Tensor] | None = None
        self.queue: torch.Tensor | None = None
        self.k = 0
        self.replans = 0

    def reset(self, states: torch.Tensor, images: dict[str, torch.Tensor] | None = None) -> None:
        """Start all environments at ``states`` (E, state_dim) (and ``images``); the history repeats the
        first state (and frame)."""
        self.history = states[:, None, :].repeat(1, self.n_obs, 1)
        self.images = None if images is None else {
            c: x[:, None].repeat(1, self.n_obs, *([1] * (x.dim() - 1))) for c, x in images.items()}
        self.queue, self.k = None, 0

    def act(self, states: torch.Tensor, images: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The next action (E, action_dim) given the current states (E, state_dim) (and frames)."""
        assert self.history is not None, "call reset() first"
        self.history = torch.cat([self.history[:, 1:], states[:, None, :]], dim=1)
        if self.images is not None:
            assert images is not None, "a camera policy's act() needs the current frames"
            self.images = {c: torch.cat([h[:, 1:], images[c][:, None]], dim=1) for c, h in self.images.items()}
        if self.queue is None or self.k >= self.n_action_steps:
            self.queue, self.k = (self.plan(self.history) if self.images is None
                                  else self.plan(self.history, self.images)), 0
            self.replans += 1
        action = self.queue[:, self.k]
        self.k += 1
        return action
