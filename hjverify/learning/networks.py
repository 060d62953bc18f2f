"""Small MLPs for policies and critics, and the scales that normalise their inputs and outputs."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def obs_scale(system) -> np.ndarray:
    """Per-coordinate input scale: the largest magnitude of the system's default grid box."""
    low, high, _ = system.default_domain()
    return np.maximum(np.abs(low), np.abs(high))


def margin_scale(system) -> float:
    """Output scale of the safety critic: the largest |g| on a coarse grid of the default box."""
    from ..grid import Grid

    return float(np.max(np.abs(system.margin(Grid.for_system(system, 9).states()))))


class MLP(nn.Module):
    """``obs [N, d] -> [N, n_out]``, ReLU hidden layers. Inputs are divided by ``obs_scale`` first."""

    def __init__(self, d_in: int, n_out: int, hidden: tuple[int, ...], obs_scale=None):
        super().__init__()
        layers, d = [], d_in
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, n_out))
        self.net = nn.Sequential(*layers)
        scale = torch.ones(d_in) if obs_scale is None else torch.as_tensor(obs_scale, dtype=torch.float32)
        self.register_buffer("obs_scale", scale.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x / self.obs_scale)


class SafetyCritic(nn.Module):
    """Twin safety Q networks; ``forward`` returns the conservative (elementwise min) estimate."""

    def __init__(self, d_in: int, n_actions: int, hidden: tuple[int, ...], obs_scale=None, out_scale: float = 1.0):
        super().__init__()
        self.q1 = MLP(d_in, n_actions, hidden, obs_scale)
        self.q2 = MLP(d_in, n_actions, hidden, obs_scale)
        self.register_buffer("out_scale", torch.tensor(float(out_scale)))
        # Start optimistic (Q ≈ +out_scale everywhere): an untrained critic trusts the policy instead of
        # replacing every action by the argmax of noise (which plays one constant action and falls in ~9 steps).
        for q in (self.q1, self.q2):
            torch.nn.init.constant_(q.net[-1].bias, 1.0)

    def both(self, x):
        return self.q1(x) * self.out_scale, self.q2(x) * self.out_scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.both(x)
        return torch.minimum(a, b)
