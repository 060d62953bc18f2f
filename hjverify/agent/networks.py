"""Small MLPs for policies and critics, and the scales that normalise their inputs and outputs."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..solving.grid import Grid


def obs_scale(system) -> np.ndarray:
    """Per-coordinate input scale: the largest magnitude of the system's default grid box."""
    low, high, _ = system.default_domain()
    return np.maximum(np.abs(low), np.abs(high))


def margin_scale(system) -> float:
    """Output scale of the safety critic: the largest |g| on a coarse grid of the default box."""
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


class TwinMLP(nn.Module):
    """Two MLPs of the same shape evaluated in one pass: ``obs [N, d] -> [2, N, n_out]``.

    The weights of layer k are one tensor ``[2, d_k, d_{k+1}]``, so each layer is one batched matrix product for
    both twins (half the operations of two separate networks; on small networks the operations' overhead is the
    cost). Initialised as ``torch.nn.Linear`` is (uniform in ±1/√fan_in). :meth:`member_state` gives twin i's
    tensors under :class:`MLP`'s names, which is how checkpoints store them.
    """

    def __init__(self, d_in: int, n_out: int, hidden: tuple[int, ...], obs_scale=None):
        super().__init__()
        dims = [d_in, *hidden, n_out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            bound = 1.0 / np.sqrt(a)
            self.weights.append(nn.Parameter(torch.empty(2, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(2, 1, b).uniform_(-bound, bound)))
        scale = torch.ones(d_in) if obs_scale is None else torch.as_tensor(obs_scale, dtype=torch.float32)
        self.register_buffer("obs_scale", scale.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = (x / self.obs_scale).expand(2, -1, -1)
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            z = torch.baddbmm(b, z, w)
            if k < last:
                z = torch.relu(z)
        return z

    def member_state(self, i: int) -> dict:
        """Twin ``i``'s tensors as :class:`MLP`'s ``state_dict`` (``net.{2k}.weight`` is ``[out, in]``)."""
        out = {}
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"net.{2 * k}.weight"] = w[i].detach().t().contiguous()
            out[f"net.{2 * k}.bias"] = b[i, 0].detach().clone()
        out["obs_scale"] = self.obs_scale.detach().clone()
        return out

    @torch.no_grad()
    def load_members(self, states: list[dict]) -> None:
        """Inverse of :meth:`member_state` for both twins."""
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            w.copy_(torch.stack([sd[f"net.{2 * k}.weight"].t() for sd in states]))
            b.copy_(torch.stack([sd[f"net.{2 * k}.bias"][None] for sd in states]))
        self.obs_scale.copy_(states[0]["obs_scale"])


class SafetyCritic(nn.Module):
    """Twin safety Q networks; ``forward`` returns the conservative (elementwise min) estimate."""

    def __init__(self, d_in: int, n_actions: int, hidden: tuple[int, ...], obs_scale=None, out_scale: float = 1.0):
        super().__init__()
        self.twin = TwinMLP(d_in, n_actions, hidden, obs_scale)
        self.register_buffer("out_scale", torch.tensor(float(out_scale)))
        # Start optimistic (Q ≈ +out_scale everywhere): an untrained critic trusts the policy instead of
        # replacing every action by the argmax of noise (which plays one constant action and falls in ~9 steps).
        with torch.no_grad():
            self.twin.biases[-1].fill_(1.0)

    def both(self, x) -> torch.Tensor:
        """Both twins' Q-values, ``[2, N, n_actions]``, in the margin's units."""
        return self.twin(x) * self.out_scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.both(x).min(dim=0).values
