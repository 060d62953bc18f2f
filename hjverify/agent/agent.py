"""Discrete SAC (Christodoulou, 2019) with a twin safety critic trained on the discounted safety target."""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F

from ..solving.bellman import safety_backup
from .config import TrainConfig
from .fast_updates import NumpyUpdates
from .networks import MLP, SafetyCritic, TwinMLP


def safety_target(g, g_next, failed, q_next_target, gamma: float):
    """Target of the safety critic for a batch of transitions (torch tensors, shape [B]).

    ``y = (1 − γ)·g(s) + γ·min{g(s), V'}`` with ``V' = g(s')`` at a failure transition (the failed state's
    margin; the episode ends there) and ``V' = max_a' Q̄_safe(s', a')`` otherwise (ordinary steps and time-limit
    truncations bootstrap). ``q_next_target`` is ``[B, n_actions]``, already the min over the twin targets.
    The backup is :func:`hjverify.bellman.safety_backup`, the solver's.
    """
    v_next = torch.where(failed, g_next, q_next_target.max(dim=1).values)
    return safety_backup(g, v_next, gamma)


class Agent(torch.nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, cfg: TrainConfig, obs_scale, margin_scale: float):
        super().__init__()
        h = cfg.hidden
        self.cfg = cfg
        self.n_actions = n_actions
        self.gamma_safety = cfg.gamma_safety  #: the safety critic's current γ (a schedule may change it)
        self.policy = MLP(obs_dim, n_actions, h, obs_scale)
        self.q = TwinMLP(obs_dim, n_actions, h, obs_scale)  #: the twin task critics, in one pass
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.safety = SafetyCritic(obs_dim, n_actions, h, obs_scale, margin_scale)
        self.safety_target = copy.deepcopy(self.safety).requires_grad_(False)
        self.log_alpha = torch.nn.Parameter(torch.zeros(()))
        self.target_entropy = cfg.target_entropy_scale * float(np.log(n_actions))
        adam = {"fused": True}  # one kernel per step for all of a network's tensors
        self.opt_policy = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr, **adam)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=cfg.lr, **adam)
        self.opt_safety = torch.optim.Adam(self.safety.parameters(), lr=cfg.safety_lr, **adam)
        self._fast = None
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cfg.lr, **adam)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    @torch.no_grad()
    def sample_actions(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> np.ndarray:
        """Actions of the policy for a batch of observations ``[B, d]``: sampled from π(·|s), or its argmax."""
        logits = self.policy(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
        if greedy:
            return torch.argmax(logits, dim=-1).numpy()
        p = torch.softmax(logits, -1).numpy().astype(np.float64)
        # inverse CDF, computed as Generator.choice(n, p=...) does, one uniform draw per row
        cdf = np.cumsum(p / p.sum(axis=1, keepdims=True), axis=1)
        cdf /= cdf[:, -1:]
        u = rng.random(len(p))[:, None]
        return (u >= cdf).sum(axis=1)

    def act(self, obs: np.ndarray, rng: np.random.Generator, greedy: bool = False) -> int:
        """The action for one observation (see :meth:`sample_actions`)."""
        return int(self.sample_actions(np.asarray(obs)[None], rng, greedy)[0])

    @torch.no_grad()
    def q_safe(self, obs: np.ndarray) -> np.ndarray:
        return self.safety(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()

    def __getstate__(self):
        """Copies and pickles leave the compiled updates behind (a copy builds its own, on its own memory)."""
        return {**self.__dict__, "_fast": None}

    def numpy_updates(self):
        """The same updates as compiled loops on this agent's memory (:mod:`hjverify.agent.fast_updates`):
        several times faster on small networks. Built once; the torch optimizers' state is not shared with it."""
        if self._fast is None:
            self._fast = NumpyUpdates(self)
        return self._fast

    def update_safety(self, b) -> float:
        with torch.no_grad():
            q_next = self.safety_target(b["obs2"])
            y = safety_target(b["g"], b["g2"], b["failed"], q_next, self.gamma_safety)
        scale = self.safety.out_scale
        q = self.safety.both(b["obs"])  # [2, B, A]
        qa = q.gather(2, b["act"].view(1, -1, 1).expand(2, -1, 1))[..., 0]
        # loss in units of the margin scale, so its size does not depend on the system; summed over the twins
        loss = 2.0 * F.mse_loss(qa / scale, (y / scale).expand(2, -1))
        self.opt_safety.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_safety.step()
        _polyak(self.safety, self.safety_target, self.cfg.tau)
        return float(loss.detach())

    def update_sac(self, b) -> dict:
        cfg = self.cfg
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            logp2 = F.log_softmax(self.policy(b["obs2"]), -1)
            p2 = logp2.exp()
            qn = self.q_target(b["obs2"]).min(dim=0).values
            v2 = (p2 * (qn - alpha * logp2)).sum(-1)
            y = b["rew"] + cfg.gamma * (1.0 - b["term"].float()) * v2
        idx = b["act"].view(1, -1, 1).expand(2, -1, 1)
        qa = self.q(b["obs"]).gather(2, idx)[..., 0]
        q_loss = 2.0 * F.mse_loss(qa, y.expand(2, -1))
        self.opt_q.zero_grad(set_to_none=True)
        q_loss.backward()
        self.opt_q.step()

        logp = F.log_softmax(self.policy(b["obs"]), -1)
        p = logp.exp()
        with torch.no_grad():
            qmin = self.q(b["obs"]).min(dim=0).values
            if cfg.safety_penalty:  # the soft-penalty actor: β per unit of probability on critic-unsafe actions
                unsafe = (self.safety(b["obs"]) < cfg.threshold).to(qmin.dtype)
                qmin = qmin - cfg.safety_penalty * unsafe
        pi_loss = (p * (alpha * logp - qmin)).sum(-1).mean()
        self.opt_policy.zero_grad(set_to_none=True)
        pi_loss.backward()
        self.opt_policy.step()

        entropy = -(p * logp).sum(-1).detach().mean()
        a_loss = self.log_alpha * (entropy - self.target_entropy)
        self.opt_alpha.zero_grad(set_to_none=True)
        a_loss.backward()
        self.opt_alpha.step()
        _polyak(self.q, self.q_target, cfg.tau)
        return {"q_loss": float(q_loss.detach()), "policy_loss": float(pi_loss.detach()), "entropy": float(entropy)}


@torch.no_grad()
def _polyak(src: torch.nn.Module, dst: torch.nn.Module, tau: float) -> None:
    """``dst ← (1 − τ)·dst + τ·src`` for every parameter, in one fused operation."""
    torch._foreach_lerp_(list(dst.parameters()), list(src.parameters()), tau)
