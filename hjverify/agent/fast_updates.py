"""The agent's gradient updates in numpy, in place on the torch parameters' memory.

On networks this small (two hidden layers of 64) a torch update costs the overhead of its ~40 operations
(autograd, optimizer, dispatch), not arithmetic, and training makes five updates per environment step. This module
does the same updates — the safety critic's regression on the discounted safety target, and discrete SAC's twin-Q
regression, policy step and temperature step — with numpy on views of the torch parameters: the forward passes, the
exact gradients by hand (ReLU MLPs, softmax policy), Adam as ``torch.optim.Adam`` defines it and the Polyak steps.
The torch modules see every change and stay what is evaluated and saved. ``tests/test_learning.py`` checks every
update against torch autograd and ``torch.optim.Adam`` step for step.
"""

from __future__ import annotations

import numpy as np

from ..solving.bellman import safety_backup


class NumpyNet:
    """numpy views of K stacked ReLU MLPs: weights ``[K, a, b]``, biases ``[K, 1, b]`` (writing them writes the
    torch parameters). Built from a :class:`~hjverify.learning.networks.TwinMLP` (K = 2) or an
    :class:`~hjverify.learning.networks.MLP` (K = 1, through transposed views of its ``Linear`` weights)."""

    def __init__(self, module):
        if hasattr(module, "weights"):  # TwinMLP
            self.w = [w.detach().numpy() for w in module.weights]
            self.b = [b.detach().numpy() for b in module.biases]
        else:  # MLP: Linear weights are [out, in]
            lins = [m for m in module.net if hasattr(m, "weight")]
            self.w = [lin.weight.detach().numpy().T[None] for lin in lins]
            self.b = [lin.bias.detach().numpy()[None, None] for lin in lins]
        self.inv_scale = (1.0 / module.obs_scale.detach().numpy()).astype(np.float32)
        self.params = [*self.w, *self.b]

    def forward(self, obs: np.ndarray):
        """Outputs ``[K, B, n_out]`` and the layer inputs (for :meth:`backward`)."""
        z = np.broadcast_to(obs * self.inv_scale, (self.w[0].shape[0], *obs.shape))
        acts = [z]
        last = len(self.w) - 1
        for k in range(len(self.w)):
            z = z @ self.w[k] + self.b[k]
            if k < last:
                np.maximum(z, 0.0, out=z)
                acts.append(z)
        return z, acts

    def backward(self, acts, dz) -> list[np.ndarray]:
        """Gradients of every parameter (weights, then biases) from the output gradient ``dz``."""
        n = len(self.w)
        gw, gb = [None] * n, [None] * n
        for k in range(n - 1, -1, -1):
            gw[k] = acts[k].transpose(0, 2, 1) @ dz
            gb[k] = dz.sum(axis=1, keepdims=True)
            if k:
                dz = (dz @ self.w[k].transpose(0, 2, 1)) * (acts[k] > 0)
        return [*gw, *gb]


class NumpyAdam:
    """``torch.optim.Adam`` (no weight decay, no amsgrad) on numpy arrays, in place."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps = list(params), float(lr), betas, float(eps)
        self.m = [np.zeros_like(p) for p in self.params]
        self.v = [np.zeros_like(p) for p in self.params]
        self.t = 0

    def step(self, grads) -> None:
        self.t += 1
        b1, b2 = self.betas
        step, c2 = self.lr / (1.0 - b1**self.t), 1.0 - b2**self.t
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m *= b1
            m += (1.0 - b1) * g
            v *= b2
            v += (1.0 - b2) * g * g
            p -= (step * m / (np.sqrt(v / c2) + self.eps)).astype(p.dtype, copy=False)


def polyak(targets, params, tau: float) -> None:
    """``target ← target + τ·(param − target)`` for each pair, in place."""
    for tp, p in zip(targets, params):
        tp += tau * (p - tp)


def _twin_regression(net: NumpyNet, obs, act, y):
    """Loss ``2·mean((Q_i(s, a) − y)²)`` over both twins and its gradients."""
    q, acts = net.forward(obs)
    rows = np.arange(len(y))
    err = q[:, rows, act] - y
    dz = np.zeros_like(q)
    dz[:, rows, act] = (2.0 / len(y)) * err
    return float(2.0 * np.mean(err**2)), net.backward(acts, dz)


def _log_softmax(z):
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


class NumpyUpdates:
    """The numpy twins of :meth:`Agent.update_safety` and :meth:`Agent.update_sac`."""

    def __init__(self, agent):
        cfg = agent.cfg
        self.agent, self.tau = agent, float(cfg.tau)
        self.safety, self.safety_target = NumpyNet(agent.safety.twin), NumpyNet(agent.safety_target.twin)
        self.out_scale = float(agent.safety.out_scale)
        self.opt_safety = NumpyAdam(self.safety.params, cfg.safety_lr)
        self.q, self.q_target = NumpyNet(agent.q), NumpyNet(agent.q_target)
        self.policy = NumpyNet(agent.policy)
        self.log_alpha = agent.log_alpha.detach().numpy()
        self.opt_q = NumpyAdam(self.q.params, cfg.lr)
        self.opt_policy = NumpyAdam(self.policy.params, cfg.lr)
        self.opt_alpha = NumpyAdam([self.log_alpha], cfg.lr)
        self.gamma, self.target_entropy = float(cfg.gamma), float(agent.target_entropy)
        self.penalty, self.threshold = float(cfg.safety_penalty), float(cfg.threshold)

    def q_safe(self, obs: np.ndarray) -> np.ndarray:
        """The safety critic's conservative Q-values at one observation (as :meth:`Agent.q_safe`)."""
        q, _ = self.safety.forward(np.asarray(obs, np.float32)[None])
        return q.min(axis=0)[0] * self.out_scale

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """A sampled action of the policy at one observation (as :meth:`Agent.act`: one uniform draw, inverse CDF)."""
        z, _ = self.policy.forward(np.asarray(obs, np.float32)[None])
        p = np.exp(_log_softmax(z[0].astype(np.float64)))
        cdf = np.cumsum(p / p.sum(axis=1, keepdims=True), axis=1)
        cdf /= cdf[:, -1:]
        return int((rng.random(1)[:, None] >= cdf).sum(axis=1)[0])

    def safety_step(self, b: dict, gamma: float) -> float:
        q2, _ = self.safety_target.forward(b["obs2"])
        v_next = np.where(b["failed"], b["g2"], q2.min(axis=0).max(axis=1) * self.out_scale)
        y = np.asarray(safety_backup(b["g"], v_next, gamma), dtype=np.float32) / self.out_scale
        loss, grads = _twin_regression(self.safety, b["obs"], b["act"], y)
        self.opt_safety.step(grads)
        polyak(self.safety_target.params, self.safety.params, self.tau)
        return loss

    def sac_step(self, b: dict) -> dict:
        alpha = float(np.exp(self.log_alpha))
        logp2 = _log_softmax(self.policy.forward(b["obs2"])[0][0])
        qn = self.q_target.forward(b["obs2"])[0].min(axis=0)
        v2 = (np.exp(logp2) * (qn - alpha * logp2)).sum(-1)
        y = (b["rew"] + self.gamma * (1.0 - b["term"].astype(np.float32)) * v2).astype(np.float32)
        q_loss, grads = _twin_regression(self.q, b["obs"], b["act"], y)
        self.opt_q.step(grads)

        z, acts = self.policy.forward(b["obs"])
        logp = _log_softmax(z[0])
        p = np.exp(logp)
        qmin = self.q.forward(b["obs"])[0].min(axis=0)  # after the critic's step, as in the torch update
        if self.penalty:  # the soft-penalty actor (as the torch update)
            qs = self.safety.forward(b["obs"])[0].min(axis=0) * self.out_scale
            qmin = qmin - self.penalty * (qs < self.threshold).astype(qmin.dtype)
        c = alpha * logp - qmin
        pi_loss = float(np.mean((p * c).sum(-1)))
        # d/dz_j of Σ_a p_a (α log p_a − Q_a) is p_j (c_j − Σ_a p_a c_a) (the α from d log p cancels)
        dz = (p * (c - (p * c).sum(-1, keepdims=True)) / len(p))[None].astype(np.float32)
        self.opt_policy.step(self.policy.backward(acts, dz))

        entropy = float(-(p * logp).sum(-1).mean())
        self.opt_alpha.step([np.asarray(entropy - self.target_entropy, dtype=np.float32)])
        polyak(self.q_target.params, self.q.params, self.tau)
        return {"q_loss": q_loss, "policy_loss": pi_loss, "entropy": entropy}
