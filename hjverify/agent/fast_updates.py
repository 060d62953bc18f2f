"""The agent's gradient updates as compiled loops, in place on the torch parameters' memory.

On networks this small (two hidden layers of 64) a torch update costs the overhead of its ~40 operations
(autograd, optimizer, dispatch), not arithmetic, and training makes five updates per environment step. This module
does the same updates — the safety critic's regression on the discounted safety target, and discrete SAC's twin-Q
regression, policy step and temperature step — on views of the torch parameters: the forward passes, the exact
gradients by hand (ReLU MLPs, softmax policy), Adam as ``torch.optim.Adam`` defines it and the Polyak steps, each
update one or two compiled calls (numba; the matrix products are BLAS's) in float32 throughout. The torch modules
see every change and stay what is evaluated and saved. ``tests/test_learning_recipes.py`` checks every update
against torch autograd and ``torch.optim.Adam`` step for step.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg.cython_blas  # noqa: F401  the compiled products' BLAS, loaded now so thread limits reach it
from numba import njit
from numba.typed import List

_F = np.float32


class NumpyNet:
    """numpy views of K stacked ReLU MLPs: weights ``[K, a, b]``, biases ``[K, 1, b]`` (writing them writes the
    torch parameters). Built from a :class:`~hjverify.learning.networks.TwinMLP` (K = 2) or an
    :class:`~hjverify.learning.networks.MLP` (K = 1, through transposed views of its ``Linear`` weights)."""

    def __init__(self, module):
        if hasattr(module, "weights"):  # TwinMLP
            self.w = [w.detach().numpy() for w in module.weights]
            self.b = [b.detach().numpy() for b in module.biases]
            self.lin_w = self.lin_b = None
        else:  # MLP: Linear weights are [out, in]
            lins = [m for m in module.net if hasattr(m, "weight")]
            self.lin_w = [lin.weight.detach().numpy() for lin in lins]
            self.lin_b = [lin.bias.detach().numpy() for lin in lins]
            self.w = [w.T[None] for w in self.lin_w]
            self.b = [b[None, None] for b in self.lin_b]
        self.inv_scale = (1.0 / module.obs_scale.detach().numpy()).astype(np.float32)

    def forward(self, obs: np.ndarray):
        """Outputs ``[K, B, n_out]``."""
        z = np.broadcast_to(obs * self.inv_scale, (self.w[0].shape[0], *obs.shape))
        last = len(self.w) - 1
        for k in range(len(self.w)):
            z = z @ self.w[k] + self.b[k]
            if k < last:
                np.maximum(z, 0.0, out=z)
        return z

    def params(self) -> list[np.ndarray]:
        """The parameters' own arrays (weights, then biases), C-contiguous, as the compiled steps write them."""
        ps = [*self.w, *self.b] if self.lin_w is None else [*self.lin_w, *self.lin_b]
        for p in ps:
            if not p.flags.c_contiguous:
                raise ValueError("the compiled updates need C-contiguous parameters")
        return ps


def _flat(arrays) -> List:
    """A typed list of flat views (never copies) of C-contiguous arrays."""
    out = List()
    for a in arrays:
        f = a.reshape(-1)
        if not np.shares_memory(f, a):
            raise ValueError("a parameter's flat view is a copy")
        out.append(f)
    return out


class _Adam:
    """``torch.optim.Adam`` (no weight decay, no amsgrad) on a network's arrays, in place, with its gradient
    buffers (``grads``, the shapes of ``params``, written by the compiled steps)."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.lr, self.betas, self.eps, self.t = float(lr), betas, float(eps), 0
        self.grads = [np.zeros_like(p) for p in params]
        self._p, self._g = _flat(params), _flat(self.grads)
        self._m, self._v = _flat([np.zeros_like(p) for p in params]), _flat([np.zeros_like(p) for p in params])

    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        _adam(self._p, self._g, self._m, self._v, _F(b1), _F(1.0 - b1), _F(b2), _F(1.0 - b2),
              _F(self.lr / (1.0 - b1**self.t)), _F(1.0 - b2**self.t), _F(self.eps))


@njit(cache=True, error_model="numpy")
def _adam(ps, gs, ms, vs, b1, c1, b2, cb2, step, c2, eps):
    # moments below the smallest normal float32 are flushed to zero: a gradient that stays 0 (a dead unit) decays
    # its moment through the subnormals for ~150 steps, where x86 arithmetic is ~100x slower, and the step such a
    # moment makes is below every parameter's rounding
    tiny = np.float32(1.1754944e-38)
    for i in range(len(ps)):
        p, g, m, v = ps[i], gs[i], ms[i], vs[i]
        for j in range(p.size):
            mj = m[j] * b1 + c1 * g[j]
            mj = np.float32(0.0) if abs(mj) < tiny else mj  # NaN kept
            m[j] = mj
            vj = v[j] * b2 + (cb2 * g[j]) * g[j]
            vj = np.float32(0.0) if vj < tiny else vj
            v[j] = vj
            p[j] = p[j] - (step * mj) / (np.float32(np.sqrt(vj / c2)) + eps)


@njit(cache=True, error_model="numpy")
def _polyak(targets, params, tau):
    """``target ← target + τ·(param − target)`` for each pair of flat arrays, in place."""
    for i in range(len(targets)):
        t, p = targets[i], params[i]
        for j in range(t.size):
            t[j] = t[j] + tau * (p[j] - t[j])


@njit(cache=True, error_model="numpy")
def _bias_relu(z, b, relu):
    """``z += b`` row by row, then ``max(z, 0)`` (NaN kept, as ``np.maximum``) when ``relu``; in place."""
    for r in range(z.shape[0]):
        row = z[r]
        for j in range(row.shape[0]):
            v = row[j] + b[j]
            if relu and not v > np.float32(0.0):
                v = np.float32(0.0) if v == v else v
            row[j] = v


@njit(cache=True, error_model="numpy")
def _relu_mask(d, a):
    """``d`` where ``a > 0``, else exactly 0 (as torch's ReLU backward), in place."""
    for r in range(d.shape[0]):
        dr, ar = d[r], a[r]
        for j in range(dr.shape[0]):
            if not ar[j] > np.float32(0.0):
                dr[j] = np.float32(0.0)


@njit(cache=True, error_model="numpy")
def _rows_sum(dz, out):
    """``out[j] = Σ_r dz[r, j]``, the rows added in order."""
    out[:] = np.float32(0.0)
    for r in range(dz.shape[0]):
        out += dz[r]


@njit(cache=True, error_model="numpy")
def _twin(x, ws, bs, k):
    """Twin ``k`` of stacked ReLU MLPs (weights ``[2, a, b]``) on ``x [B, d]``: the output and each layer's input."""
    acts = List()
    z = x
    n = len(ws)
    for layer in range(n):
        acts.append(z)
        z = np.dot(z, ws[layer][k])
        _bias_relu(z, bs[layer][k][0], layer < n - 1)
    return z, acts


@njit(cache=True, error_model="numpy")
def _twin_backward(acts, dz, ws, k, gws, gbs):
    for layer in range(len(ws) - 1, -1, -1):
        a = acts[layer]
        gws[layer][k][:, :] = np.dot(a.T, dz)
        _rows_sum(dz, gbs[layer][k][0])
        if layer:
            d = np.dot(dz, ws[layer][k].T)
            _relu_mask(d, a)
            dz = d


@njit(cache=True, error_model="numpy")
def _mlp(x, ws, bs):
    """A ReLU MLP of ``Linear`` weights ``[out, in]`` on ``x [B, d]``: the output and each layer's input."""
    acts = List()
    z = x
    n = len(ws)
    for layer in range(n):
        acts.append(z)
        z = np.dot(z, ws[layer].T)
        _bias_relu(z, bs[layer], layer < n - 1)
    return z, acts


@njit(cache=True, error_model="numpy")
def _mlp_backward(acts, dz, ws, gws, gbs):
    for layer in range(len(ws) - 1, -1, -1):
        a = acts[layer]
        gws[layer][:, :] = np.dot(dz.T, a)
        _rows_sum(dz, gbs[layer])
        if layer:
            d = np.dot(dz, ws[layer])
            _relu_mask(d, a)
            dz = d


@njit(cache=True, error_model="numpy")
def _log_softmax(z):
    out = np.empty_like(z)
    for r in range(z.shape[0]):
        m = z[r].max()
        s = np.float32(0.0)
        for a in range(z.shape[1]):
            s += np.exp(z[r, a] - m)
        ls = np.log(s)
        for a in range(z.shape[1]):
            out[r, a] = (z[r, a] - m) - ls
    return out


@njit(cache=True, error_model="numpy")
def _twin_regression(x, act, y, ws, bs, gws, gbs):
    """``2·mean((Q_i(s, a) − y)²)`` over both twins; its gradients into ``gws``/``gbs``."""
    n = x.shape[0]
    c = np.float32(2.0 / n)
    loss = 0.0
    for k in range(2):
        q, acts = _twin(x, ws, bs, k)
        dz = np.zeros_like(q)
        for r in range(n):
            e = q[r, act[r]] - y[r]
            dz[r, act[r]] = c * e
            loss += e * e
        _twin_backward(acts, dz, ws, k, gws, gbs)
    return loss / n


@njit(cache=True, error_model="numpy")
def _twin_min(x, ws, bs):
    qa, _ = _twin(x, ws, bs, 0)
    qb, _ = _twin(x, ws, bs, 1)
    return np.minimum(qa, qb)


@njit(cache=True, error_model="numpy")
def _safety_loss(x, x2, act, failed, g, g2, gamma, omg, out_scale, ws, bs, tws, tbs, gws, gbs):
    """The safety critic's regression on ``(1 − γ)·g + γ·min{g, V(s')}`` (``V(s') = g(s')`` on failure)."""
    n = x.shape[0]
    q2 = _twin_min(x2, tws, tbs)
    y = np.empty(n, np.float32)
    for r in range(n):
        if failed[r]:
            vn = g2[r]
        else:
            vn = q2[r].max() * out_scale
        low = np.minimum(g[r], vn)  # NaN kept (the builtin min drops a NaN second argument)
        if gamma == np.float32(1.0):
            y[r] = low / out_scale
        else:
            y[r] = (omg * g[r] + gamma * low) / out_scale
    return _twin_regression(x, act, y, ws, bs, gws, gbs)


@njit(cache=True, error_model="numpy")
def _critic_loss(x, x2, act, rew, term, gamma, alpha, pws, pbs, qws, qbs, tws, tbs, gws, gbs):
    """SAC's twin-Q regression on ``r + γ·(1 − term)·Σ_a π(a|s')·(min_i Q'_i(s', a) − α·log π(a|s'))``."""
    n = x.shape[0]
    z2, _ = _mlp(x2, pws, pbs)
    logp2 = _log_softmax(z2)
    qn = _twin_min(x2, tws, tbs)
    y = np.empty(n, np.float32)
    for r in range(n):
        v2 = np.float32(0.0)
        for a in range(qn.shape[1]):
            v2 += np.exp(logp2[r, a]) * (qn[r, a] - alpha * logp2[r, a])
        y[r] = rew[r] + (gamma * (np.float32(1.0) - np.float32(term[r]))) * v2
    return _twin_regression(x, act, y, qws, qbs, gws, gbs)


@njit(cache=True, error_model="numpy")
def _actor_loss(x, alpha, penalty, threshold, out_scale, pws, pbs, qws, qbs, sws, sbs, gws, gbs):
    """The policy's ``mean_s Σ_a π(a|s)·(α·log π(a|s) − Q(s, a))`` (``Q`` less ``penalty`` where the safety critic
    is below ``threshold``), its gradients into ``gws``/``gbs``; returns the loss and the mean entropy."""
    n = x.shape[0]
    z, acts = _mlp(x, pws, pbs)
    logp = _log_softmax(z)
    qmin = _twin_min(x, qws, qbs)
    if penalty != np.float32(0.0):
        qs = _twin_min(x, sws, sbs)
        for r in range(n):
            for a in range(qmin.shape[1]):
                if qs[r, a] * out_scale < threshold:
                    qmin[r, a] = qmin[r, a] - penalty
    dz = np.empty_like(z)
    loss, entropy = 0.0, 0.0
    for r in range(n):
        pc, h = np.float32(0.0), np.float32(0.0)
        for a in range(z.shape[1]):
            p = np.exp(logp[r, a])
            c = alpha * logp[r, a] - qmin[r, a]
            dz[r, a] = c
            pc += p * c
            h -= p * logp[r, a]
        loss += pc
        entropy += h
        # d/dz_j of Σ_a p_a (α log p_a − Q_a) is p_j (c_j − Σ_a p_a c_a) (the α from d log p cancels)
        for a in range(z.shape[1]):
            dz[r, a] = np.exp(logp[r, a]) * (dz[r, a] - pc) / np.float32(n)
    _mlp_backward(acts, dz, pws, gws, gbs)
    return loss / n, entropy / n


class NumpyUpdates:
    """The compiled twins of :meth:`Agent.update_safety` and :meth:`Agent.update_sac` (``updates="numpy"``)."""

    def __init__(self, agent):
        cfg = agent.cfg
        self.agent, self.tau = agent, _F(cfg.tau)
        self.safety, self.safety_target = NumpyNet(agent.safety.twin), NumpyNet(agent.safety_target.twin)
        self.q, self.q_target = NumpyNet(agent.q), NumpyNet(agent.q_target)
        self.policy = NumpyNet(agent.policy)
        self.out_scale = float(agent.safety.out_scale)
        self.log_alpha = agent.log_alpha.detach().numpy()
        self.opt_safety = _Adam(self.safety.params(), cfg.safety_lr)
        self.opt_q = _Adam(self.q.params(), cfg.lr)
        self.opt_policy = _Adam(self.policy.params(), cfg.lr)
        self.opt_alpha = _Adam([self.log_alpha.reshape(1)], cfg.lr)
        self.gamma, self.target_entropy = float(cfg.gamma), float(agent.target_entropy)
        self.penalty, self.threshold = float(cfg.safety_penalty), float(cfg.threshold)
        for net in (self.safety_target, self.q, self.q_target, self.policy):  # one input scaling for all (_obs)
            if not np.array_equal(net.inv_scale, self.safety.inv_scale):
                raise ValueError("the compiled updates need one observation scale for every network")
        lists = lambda net: (List(net.w), List(net.b))  # noqa: E731
        self._s, self._st, self._q, self._qt = (lists(n) for n in (self.safety, self.safety_target, self.q,
                                                                   self.q_target))
        self._pol = (List(self.policy.lin_w), List(self.policy.lin_b))
        self._grads = {name: (List(opt.grads[:len(opt.grads) // 2]), List(opt.grads[len(opt.grads) // 2:]))
                       for name, opt in (("s", self.opt_safety), ("q", self.opt_q), ("pol", self.opt_policy))}
        self._polyak_s = (_flat(self.safety_target.params()), _flat(self.safety.params()))
        self._polyak_q = (_flat(self.q_target.params()), _flat(self.q.params()))

    def q_safe(self, obs: np.ndarray) -> np.ndarray:
        """The safety critic's conservative Q-values at one observation (as :meth:`Agent.q_safe`)."""
        q = self.safety.forward(np.asarray(obs, np.float32)[None])
        return q.min(axis=0)[0] * self.out_scale

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """A sampled action of the policy at one observation (as :meth:`Agent.act`: one uniform draw, inverse CDF)."""
        z = self.policy.forward(np.asarray(obs, np.float32)[None])[0].astype(np.float64)
        z = z - z.max(axis=-1, keepdims=True)
        p = np.exp(z - np.log(np.exp(z).sum(axis=-1, keepdims=True)))
        cdf = np.cumsum(p / p.sum(axis=1, keepdims=True), axis=1)
        cdf /= cdf[:, -1:]
        return int((rng.random(1)[:, None] >= cdf).sum(axis=1)[0])

    def _obs(self, obs) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(obs, np.float32) * self.safety.inv_scale)

    def safety_step(self, b: dict, gamma: float) -> float:
        loss = _safety_loss(self._obs(b["obs"]), self._obs(b["obs2"]), b["act"], b["failed"], b["g"], b["g2"],
                            _F(gamma), _F(1.0 - gamma), _F(self.out_scale), *self._s, *self._st, *self._grads["s"])
        self.opt_safety.step()
        _polyak(*self._polyak_s, self.tau)
        return float(loss)

    def sac_step(self, b: dict) -> dict:
        alpha = _F(np.exp(self.log_alpha))
        x = self._obs(b["obs"])
        q_loss = _critic_loss(x, self._obs(b["obs2"]), b["act"], b["rew"], b["term"], _F(self.gamma), alpha,
                              *self._pol, *self._q, *self._qt, *self._grads["q"])
        self.opt_q.step()
        pi_loss, entropy = _actor_loss(x, alpha, _F(self.penalty), _F(self.threshold), _F(self.out_scale),
                                       *self._pol, *self._q, *self._s, *self._grads["pol"])
        self.opt_policy.step()
        self.opt_alpha.grads[0][0] = _F(entropy - self.target_entropy)
        self.opt_alpha.step()
        _polyak(*self._polyak_q, self.tau)
        return {"q_loss": float(q_loss), "policy_loss": float(pi_loss), "entropy": float(entropy)}
