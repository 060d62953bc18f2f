"""The fast trainer: several seeds of one configuration in one compiled JAX program (``updates="jax"``).

The torch / numpy trainer (:mod:`.train`) stays the reference; this one runs the same algorithm — the safety
critic's regression on the discounted safety target, discrete SAC's twin-Q regression, policy and temperature
steps, the soft-penalty actor, Adam as ``torch.optim.Adam`` defines it, Polyak steps, the least-restrictive filter
with an annealed γ and an adaptive threshold, the monitor — with the networks, the optimisers and the replay buffer
as JAX arrays that stay on the device. Per environment step there are two compiled calls (for all seeds at
once when vmapped, per seed otherwise): ``learn`` (add each seed's last transition to its replay, then that step's gradient updates) and ``act`` (the
policy's sample and the filter's verdict). The environments stay Gymnasium's own: each seed steps the environment
its system's :class:`~hjverify.systems.env.EnvLink` makes (``gym.make``, wrappers and the shield included), so the
step, termination and truncation are Gymnasium's by construction; ``tests/test_jax_train.py`` replays a run's
actions in ``gym.make`` and compares.

What differs from the reference is only the random stream (JAX's PRNG instead of numpy's ``Generator``) and the
floating-point order of the compiled arithmetic: the two trainers agree in distribution, not bit for bit
(``hjverify bench --train`` runs both side by side). The networks start from the same torch initialisation as the
reference for the same seed, and the trained parameters are written back into a torch :class:`Agent`, so
checkpoints, the threshold rule, the audit and the experiment are unchanged.

On a CPU each seed has its own compiled program (``mapping="loop"``), the seeds dealt to one thread per core
(compiled calls from one thread run one after another; from several threads, side by side), and a seed that
does not learn this step skips its updates. On an accelerator all seeds are one batched program (``mapping="vmap"``). ``mapping`` overrides the
choice. The arithmetic per environment step is what it is in the reference (five updates of a 256-row minibatch
through 64 × 64 networks, about 52 MFLOP counted by XLA), so on a CPU the gain is bounded by the machine's
matrix-multiply rate; ``hjverify bench --train`` prints it.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import replace

import numpy as np
import torch

from ..agent.agent import Agent
from ..agent.config import TrainConfig
from ..agent.networks import margin_scale, obs_scale
from ..errors import InputError
from ..evaluate.shield import SafetyShield
from ..progress import Stages
from ..safeio import check_interrupt
from ..systems.env import env_link
from .result import TrainingResult
from .starts import Starts
from .threshold import certified_threshold, choose_threshold, monitor_record, training_certificates

_BETAS, _EPS = (0.9, 0.999), 1e-8
_LOSSES = ("safety_loss", "q_loss", "policy_loss", "entropy")
_DTYPES = {"obs": np.float32, "act": np.int32, "rew": np.float32, "obs2": np.float32, "term": bool, "failed": bool,
           "g": np.float32, "g2": np.float32}


# ---------------------------------------------------------------------------------------------------------------
# parameters: torch <-> JAX


def _twin_arrays(twin) -> list:
    """A TwinMLP's layers as ``[(w [2, a, b], b [2, 1, b]), ...]`` numpy float32."""
    return [(w.detach().numpy().copy(), b.detach().numpy().copy()) for w, b in zip(twin.weights, twin.biases)]


def _mlp_arrays(mlp) -> list:
    """An MLP's ``Linear`` layers as ``[(w [1, in, out], b [1, 1, out]), ...]``."""
    lins = [m for m in mlp.net if hasattr(m, "weight")]
    return [(lin.weight.detach().numpy().T.copy()[None], lin.bias.detach().numpy().copy()[None, None])
            for lin in lins]


def agent_params(agent: Agent) -> dict:
    """The agent's networks as numpy arrays in the layout the compiled updates use."""
    return {"pol": _mlp_arrays(agent.policy), "q": _twin_arrays(agent.q), "qt": _twin_arrays(agent.q_target),
            "s": _twin_arrays(agent.safety.twin), "st": _twin_arrays(agent.safety_target.twin),
            "la": np.asarray(agent.log_alpha.detach().numpy(), np.float32)}


@torch.no_grad()
def load_agent_params(agent: Agent, p: dict) -> None:
    """Write :func:`agent_params`-shaped arrays back into the torch agent (what is saved and evaluated)."""
    for twin, layers in ((agent.q, p["q"]), (agent.q_target, p["qt"]), (agent.safety.twin, p["s"]),
                         (agent.safety_target.twin, p["st"])):
        for (w, b), (tw, tb) in zip(layers, zip(twin.weights, twin.biases)):
            tw.copy_(torch.from_numpy(np.array(w, np.float32)))
            tb.copy_(torch.from_numpy(np.array(b, np.float32)))
    lins = [m for m in agent.policy.net if hasattr(m, "weight")]
    for (w, b), lin in zip(p["pol"], lins):
        lin.weight.copy_(torch.from_numpy(np.asarray(w, np.float32)[0].T.copy()))
        lin.bias.copy_(torch.from_numpy(np.array(b, np.float32)[0, 0]))
    agent.log_alpha.copy_(torch.as_tensor(float(np.asarray(p["la"]))))


# ---------------------------------------------------------------------------------------------------------------
# the compiled program


class _Program:
    """The jitted ``learn`` / ``act`` / ``q_max`` of one configuration (shapes fixed by it and the system)."""

    def __init__(self, cfg: TrainConfig, n_actions: int, obs_dim: int, inv_scale, out_scale: float,
                 target_entropy: float, mapping: str):
        import jax
        import jax.numpy as jnp

        self.jax, self.jnp, self.cfg = jax, jnp, cfg
        self.n_actions, self.obs_dim, self.mapping = n_actions, obs_dim, mapping
        self.inv_scale = jnp.asarray(inv_scale, jnp.float32)
        self.out_scale = float(out_scale)
        self.target_entropy = float(target_entropy)
        over = jax.vmap if mapping == "vmap" else (lambda f: f)
        self._learn = jax.jit(over(self._learn_one), donate_argnums=0)
        self._act = jax.jit(over(self._act_one))
        self._q_max = jax.jit(jax.vmap(self._q_max_one, in_axes=(0, None)))
        self._q_max_single = jax.jit(self._q_max_one)

    # -- helpers -------------------------------------------------------------------------------------------------

    def _forward(self, layers, x):
        """``x [B, d]`` through K stacked ReLU MLPs → ``[K, B, n_out]`` (inputs scaled as the torch modules do)."""
        jnp = self.jnp
        z = jnp.broadcast_to(x * self.inv_scale, (layers[0][0].shape[0], *x.shape))
        for k, (w, b) in enumerate(layers):
            z = z @ w + b
            if k < len(layers) - 1:
                z = jnp.maximum(z, 0.0)
        return z

    def _adam(self, params, grads, opt):
        """One ``torch.optim.Adam`` step (no weight decay): ``p ← p − lr/(1−β₁ᵗ)·m / (√(v/(1−β₂ᵗ)) + ε)``."""
        jax, jnp = self.jax, self.jnp
        (m, v, t), lr = opt
        b1, b2 = _BETAS
        t = t + 1.0
        m = jax.tree.map(lambda m_, g: b1 * m_ + (1.0 - b1) * g, m, grads)
        v = jax.tree.map(lambda v_, g: b2 * v_ + (1.0 - b2) * g * g, v, grads)
        step, c2 = lr / (1.0 - b1**t), 1.0 - b2**t
        params = jax.tree.map(lambda p, m_, v_: p - step * m_ / (jnp.sqrt(v_ / c2) + _EPS), params, m, v)
        return params, (m, v, t)

    def _polyak(self, target, params):
        tau = float(self.cfg.tau)
        return self.jax.tree.map(lambda t, p: t + tau * (p - t), target, params)

    def _sample(self, buf, n, key):
        idx = self.jax.random.randint(key, (self.cfg.batch_size,), 0, n)
        return {k: v[idx] for k, v in buf.items()}

    @staticmethod
    def _pick(q, act):
        """``q [K, B, A]`` at the actions ``act [B]`` → ``[K, B]``."""
        import jax.numpy as jnp

        return jnp.take_along_axis(q, act[None, :, None], axis=2)[..., 0]

    # -- the updates (``nets``: parameters, optimiser states; ``buf``: the replay, read only) ---------------------

    def _safety_step(self, nets, buf, n, key, gamma):
        jax, jnp = self.jax, self.jnp
        b = self._sample(buf, n, key)
        q2 = self._forward(nets["st"], b["obs2"]).min(axis=0).max(axis=1) * self.out_scale
        v_next = jnp.where(b["failed"], b["g2"], q2)
        y = ((1.0 - gamma) * b["g"] + gamma * jnp.minimum(b["g"], v_next)) / self.out_scale

        def loss(p):
            return 2.0 * jnp.mean((self._pick(self._forward(p, b["obs"]), b["act"]) - y[None]) ** 2)

        val, grads = jax.value_and_grad(loss)(nets["s"])
        s, opt = self._adam(nets["s"], grads, (nets["opt_s"], self.cfg.safety_lr))
        return {**nets, "s": s, "opt_s": opt, "st": self._polyak(nets["st"], s)}, val

    def _sac_step(self, nets, buf, n, key):
        jax, jnp, cfg = self.jax, self.jnp, self.cfg
        b = self._sample(buf, n, key)
        alpha = jnp.exp(nets["la"])
        logp2 = jax.nn.log_softmax(self._forward(nets["pol"], b["obs2"])[0])
        qn = self._forward(nets["qt"], b["obs2"]).min(axis=0)
        v2 = (jnp.exp(logp2) * (qn - alpha * logp2)).sum(-1)
        y = b["rew"] + cfg.gamma * (1.0 - b["term"].astype(jnp.float32)) * v2

        def q_loss(p):
            return 2.0 * jnp.mean((self._pick(self._forward(p, b["obs"]), b["act"]) - y[None]) ** 2)

        ql, grads = jax.value_and_grad(q_loss)(nets["q"])
        q, opt_q = self._adam(nets["q"], grads, (nets["opt_q"], cfg.lr))
        qmin = self._forward(q, b["obs"]).min(axis=0)  # after the critic's step, as in the reference
        if cfg.safety_penalty:
            qs = self._forward(nets["s"], b["obs"]).min(axis=0) * self.out_scale
            qmin = qmin - cfg.safety_penalty * (qs < cfg.threshold).astype(jnp.float32)

        def pi_loss(p):
            logp = jax.nn.log_softmax(self._forward(p, b["obs"])[0])
            return jnp.mean((jnp.exp(logp) * (alpha * logp - qmin)).sum(-1)), logp

        (pl, logp), grads = jax.value_and_grad(pi_loss, has_aux=True)(nets["pol"])
        pol, opt_pol = self._adam(nets["pol"], grads, (nets["opt_pol"], cfg.lr))
        entropy = -(jnp.exp(logp) * logp).sum(-1).mean()
        la, opt_la = self._adam(nets["la"], entropy - self.target_entropy, (nets["opt_la"], cfg.lr))
        nets = {**nets, "q": q, "opt_q": opt_q, "pol": pol, "opt_pol": opt_pol, "la": la, "opt_la": opt_la,
                "qt": self._polyak(nets["qt"], q)}
        return nets, jnp.stack([ql, pl, entropy])

    def _updates(self, nets, buf, n, key, gamma):
        """One environment step's updates: the safety critic's, then SAC's; returns the losses' sums."""
        jax, jnp, cfg = self.jax, self.jnp, self.cfg
        sums = jnp.zeros(4, jnp.float32)
        keys = jax.random.split(key, cfg.safety_updates_per_step + cfg.updates_per_step)
        if cfg.safety_updates_per_step:
            nets, ls = jax.lax.scan(lambda c, k: self._safety_step(c, buf, n, k, gamma), nets,
                                    keys[: cfg.safety_updates_per_step])
            sums = sums.at[0].set(ls.sum())
        if cfg.updates_per_step:
            nets, ls = jax.lax.scan(lambda c, k: self._sac_step(c, buf, n, k), nets,
                                    keys[cfg.safety_updates_per_step:])
            sums = sums.at[1:].set(ls.sum(axis=0))
        return nets, sums

    def _learn_one(self, st, tr, add, gamma):
        """Add the transition ``tr`` (if ``add``), then this step's updates if the seed learns now."""
        jax, jnp, cfg = self.jax, self.jnp, self.cfg
        key, sub = jax.random.split(st["key"])
        i = st["i"]
        buf = {k: v.at[i].set(jnp.where(add, tr[k], v[i])) for k, v in st["buf"].items()}
        n = jnp.where(add, jnp.minimum(st["n"] + 1, cfg.buffer_size), st["n"])
        steps = st["steps"] + add.astype(jnp.int32)
        learn = add & (steps >= cfg.learning_starts) & (n >= cfg.batch_size)
        nets, sums = jax.lax.cond(learn, lambda c: self._updates(c, buf, n, sub, gamma),
                                  lambda c: (c, jnp.zeros(4, jnp.float32)), st["nets"])
        st = {"nets": nets, "buf": buf, "i": jnp.where(add, (i + 1) % cfg.buffer_size, i), "n": n, "steps": steps,
              "key": key}
        return st, (sums, learn)

    def _act_one(self, pol, s, key, obs, threshold, explore):
        """The nominal action (uniform while exploring, else a policy sample by inverse CDF) and the filter's;
        returns the advanced key too."""
        jax, jnp, cfg = self.jax, self.jnp, self.cfg
        key, k_u, k_r = jax.random.split(key, 3)
        p = jax.nn.softmax(self._forward(pol, obs[None])[0, 0])
        cdf = jnp.cumsum(p)
        cdf = cdf / cdf[-1]
        sampled = jnp.minimum(jnp.sum(jax.random.uniform(k_u) >= cdf), self.n_actions - 1)
        nominal = jnp.where(explore, jax.random.randint(k_r, (), 0, self.n_actions), sampled).astype(jnp.int32)
        if cfg.filter != "lrsf":
            return key, nominal, jnp.asarray(False)
        q = self._forward(s, obs[None]).min(axis=0)[0] * self.out_scale
        overridden = ~(q[nominal] > threshold)
        return key, jnp.where(overridden, jnp.argmax(q), nominal).astype(jnp.int32), overridden

    def _q_max_one(self, s_params, states):
        return (self._forward(s_params, states).min(axis=0) * self.out_scale).max(axis=1)

    # -- the public calls: ``state`` is one stacked tree (vmap) or a list of per-seed trees (loop) ---------------

    def init_state(self, params: list[dict], seeds: list[int]):
        """The device state of every seed from the torch initialisation."""
        jax, cfg, d = self.jax, self.cfg, self.obs_dim

        def one(p, seed):
            f32 = lambda t: [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in t]  # noqa: E731
            zeros = lambda t: [(np.zeros_like(w), np.zeros_like(b)) for w, b in t]  # noqa: E731
            nets = {k: f32(p[k]) for k in ("pol", "q", "qt", "s", "st")}
            la, t0, cap = np.asarray(p["la"], np.float32), np.zeros((), np.float32), cfg.buffer_size
            nets.update(la=la, opt_s=(zeros(nets["s"]), zeros(nets["s"]), t0),
                        opt_q=(zeros(nets["q"]), zeros(nets["q"]), t0),
                        opt_pol=(zeros(nets["pol"]), zeros(nets["pol"]), t0),
                        opt_la=(np.zeros_like(la), np.zeros_like(la), t0))
            buf = {k: np.zeros((cap, d) if k in ("obs", "obs2") else cap, _DTYPES[k]) for k in _DTYPES}
            return {"nets": nets, "buf": buf, "i": np.zeros((), np.int32), "n": np.zeros((), np.int32),
                    "steps": np.zeros((), np.int32), "key": np.asarray(jax.random.key_data(jax.random.PRNGKey(seed)))}

        states = [one(p, s) for p, s in zip(params, seeds)]
        if self.mapping == "vmap":
            return jax.device_put(jax.tree.map(lambda *xs: np.stack(xs), *states))
        return [jax.device_put(x) for x in states]

    def learn(self, state, trans: dict, add, gamma):
        """Every seed's ``learn`` step: ``(state, (loss sums [S, 4], learned [S]))`` (the state passed in is
        donated: use the one returned)."""
        if self.mapping == "vmap":
            return self._learn(state, trans, add, gamma)
        out = [self._learn(st, {k: v[i] for k, v in trans.items()}, add[i], gamma[i])
               for i, st in enumerate(state)]  # dispatched asynchronously: the seeds' programs overlap
        got = self.jax.device_get([o[1] for o in out])  # one wait for all
        return [o[0] for o in out], (np.stack([g[0] for g in got]), np.array([bool(g[1]) for g in got]))

    def act(self, state, obs, threshold, explore):
        """Every seed's action and whether the filter overrode it: ``(state, actions, overridden)``."""
        if self.mapping == "vmap":
            key, acts, over = self._act(state["nets"]["pol"], state["nets"]["s"], state["key"], obs, threshold,
                                        explore)
            return {**state, "key": key}, np.asarray(acts), np.asarray(over)
        out = [self._act(st["nets"]["pol"], st["nets"]["s"], st["key"], obs[i], threshold[i], explore[i])
               for i, st in enumerate(state)]
        got = self.jax.device_get([(o[1], o[2]) for o in out])
        return ([{**st, "key": o[0]} for st, o in zip(state, out)], np.array([int(g[0]) for g in got]),
                np.array([bool(g[1]) for g in got]))

    def q_max(self, state, states: np.ndarray) -> np.ndarray:
        """``max_a Q̂_safe`` of every seed at ``states``: ``[S, N]``."""
        x = self.jnp.asarray(states, self.jnp.float32)
        if self.mapping == "vmap":
            return np.asarray(self._q_max(state["nets"]["s"], x))
        return np.stack([np.asarray(self._q_max_single(st["nets"]["s"], x)) for st in state])

    def log_alpha(self, state) -> np.ndarray:
        if self.mapping == "vmap":
            return np.asarray(state["nets"]["la"], np.float64)
        return np.array([float(st["nets"]["la"]) for st in state])

    def params(self, state, i: int) -> dict:
        """Seed ``i``'s networks back on the host (:func:`agent_params` layout)."""
        if self.mapping == "vmap":
            nets = self.jax.tree.map(lambda a: np.asarray(a[i]), state["nets"])
        else:
            nets = self.jax.tree.map(np.asarray, state[i]["nets"])
        return {k: nets[k] for k in ("pol", "q", "qt", "s", "st", "la")}


def default_mapping() -> str:
    """``vmap`` on an accelerator, ``loop`` on a CPU (see the module docstring)."""
    import jax

    return "loop" if jax.default_backend() == "cpu" else "vmap"


# ---------------------------------------------------------------------------------------------------------------
# the host loop


class _Seed:
    """One seed's environment and episode bookkeeping (the host side of the loop)."""

    def __init__(self, system, link, cfg: TrainConfig, trace: bool = False):
        self.cfg, self.system, self.link, self.trace = cfg, system, link, trace
        env = link.make(cfg.max_episode_steps)
        self.env = SafetyShield(env, system=system) if cfg.filter == "shield" else env
        self.env.action_space.seed(cfg.seed)
        self.steps, self.log = 0, []
        self.starts = Starts(system, link, cfg)
        self.plan, self.slot = self.starts.plan(), 0  #: (training episode, exploring) of each episode, and where
        self.ep, self.exploring = self.plan[0]
        self.threshold = float(cfg.threshold)
        self.pending = None  #: the last transition, added to the replay by the next ``learn`` call
        self.done = False  #: every episode ran (its last transition may still be pending)
        self.ended = False  #: the episode ended at the last step (logged once its transition is learned from)
        self._reset()

    def _reset(self):
        obs, _ = self.env.reset(seed=self.cfg.seed if self.slot == 0 else None)
        obs, self.start = self.starts.begin(self.env, self.exploring, self.link.observation(self.env, obs))
        self.obs = np.asarray(obs, np.float32)
        self.g = float(self.system.margin(self.link.state(self.env)))
        self.ret, self.len, self.overrides = 0.0, 0, 0
        self.loss_sum, self.loss_n = np.zeros(4), np.zeros(4)
        self.seen = {"obs": [self.obs], "actions": []} if self.trace else None

    def step(self, a: int, overridden: bool) -> bool:
        """Execute action ``a``; returns whether the episode ended."""
        cfg, env, link = self.cfg, self.env, self.link
        shield = cfg.filter == "shield"
        obs2, r, term, trunc, info = env.step(a if shield else link.action(env, a))
        if shield:
            a, overridden = info["shield"]["action"], info["shield"]["overridden"]
        obs2 = np.asarray(link.observation(env, obs2), np.float32)
        g2 = float(self.system.margin(link.state(env)))
        failed = link.failed(env, term)
        term = bool(term) or failed
        self.pending = {"obs": self.obs, "act": np.int32(a), "rew": np.float32(r), "obs2": obs2, "term": term,
                        "failed": bool(failed), "g": np.float32(self.g), "g2": np.float32(g2)}
        self.steps += 1
        self.ret += float(r)
        self.len += 1
        self.overrides += int(overridden)
        self.obs, self.g = obs2, g2
        if self.seen is not None:
            self.seen["obs"].append(obs2)
            self.seen["actions"].append(int(a))
        trunc = bool(trunc) or (self.exploring and self.len >= cfg.explore_steps)
        self.last = (bool(failed), trunc and not term)
        return term or trunc

    def record(self, t0: float, alpha: float) -> dict:
        failed, truncated = self.last
        means = {k: (float(self.loss_sum[j] / self.loss_n[j]) if self.loss_n[j] else None)
                 for j, k in enumerate(_LOSSES)}
        return {"episode": self.ep, "start": self.start, "return": self.ret, "length": self.len, "failed": failed, "truncated": truncated,
                "overrides": self.overrides, "shield_rate": self.overrides / self.len, "alpha": alpha,
                "gamma_safety": self.cfg.safety_gamma_at(self.ep), "threshold": self.threshold,
                "env_steps": self.steps, "seconds": time.perf_counter() - t0, **means,
                **({"trace": {k: np.array(v) for k, v in self.seen.items()}} if self.seen is not None else {})}


def _check_configs(configs: list[TrainConfig]) -> None:
    if not configs:
        raise InputError("no configuration to train", param="seeds")
    base = replace(configs[0], seed=0)
    for c in configs:
        if replace(c, seed=0) != base:
            raise InputError("the seeds trained together must share one configuration (only the seed differs)",
                             param="seed")
    if len({c.seed for c in configs}) != len(configs):
        raise InputError("the seeds trained together must differ", param="seed")


def train_seeds(
    system, configs: list[TrainConfig], *, progress: Callable[[dict], None] | None = None,
    certificates: dict | None = None, stages: Stages | None = None, mapping: str | None = None, trace: bool = False,
) -> list[TrainingResult]:
    """Train one configuration for several seeds in one compiled program; one :class:`TrainingResult` per
    config, in order. ``progress(record)`` is called after each seed's episode (the record has ``seed``); on a CPU
    with several seeds it is called from the seeds' threads, so it must be safe to call from any thread.
    ``seconds`` of each result is the whole program's wall time (the seeds ran together), so the seeds'
    ``env_steps / seconds`` add up to the aggregate rate. ``trace`` keeps every episode's observations and
    executed actions in its record (``trace``), for replaying it."""
    _check_configs(configs)
    stages = stages if stages is not None else Stages(False)
    cfg0 = configs[0]
    with stages("held-out certificates" if certificates is None else "setup"):
        link = env_link(system)
        system = link.system
        certs = certificates if certificates is not None else training_certificates(system, cfg0)
        agents = []
        for c in configs:
            torch.manual_seed(c.seed)
            agents.append(Agent(system.state_dim, system.n_actions, c, obs_scale(system), margin_scale(system)))
        prog = _Program(cfg0, system.n_actions, system.state_dim, 1.0 / obs_scale(system),
                        float(agents[0].safety.out_scale), agents[0].target_entropy, mapping or default_mapping())
        state = prog.init_state([agent_params(a) for a in agents], [c.seed for c in configs])
        seeds = [_Seed(system, link, c, trace) for c in configs]
    with stages(f"training ({cfg0.episodes} episodes x {len(configs)} seeds)"):
        t0 = time.perf_counter()
        state, updates = _run_loops(prog, state, seeds, certs, progress, t0)
        seconds = time.perf_counter() - t0
    results = []
    with stages("threshold (certified rule and closed-loop check)"):
        for i, (c, agent, sd) in enumerate(zip(configs, agents, seeds)):
            load_agent_params(agent, prog.params(state, i))
            res = TrainingResult(system.name, c, agent, log=sd.log, seconds=seconds, env_steps=sd.steps,
                                 gradient_updates=int(updates[i]))
            res.threshold_choice = choose_threshold(agent, system, c, certs)
            results.append(res)
            sd.env.close()
    timing = stages.timing()
    for r in results:
        r.timing = timing
    return results


class _Stopped(Exception):
    """Another thread saw an interrupt: this seed group stops."""


def _run_loops(prog: _Program, state, seeds: list[_Seed], certs: dict, progress, t0: float):
    """:func:`_loop` over all seeds: on a CPU (``loop``) the seeds are dealt to one thread per core, since
    compiled calls dispatched from one thread run one after another and from several threads side by side (the
    interrupt is checked here, in the main thread); vmapped, one loop."""
    workers = min(len(seeds), os.cpu_count() or 1)
    if prog.mapping == "vmap" or workers <= 1:
        return _loop(prog, state, seeds, certs, progress, t0, check_interrupt)
    stop = threading.Event()

    def check():
        if stop.is_set():
            raise _Stopped()

    groups = [list(range(k, len(seeds), workers)) for k in range(workers)]
    with ThreadPoolExecutor(max_workers=workers) as ex:
        futures = [ex.submit(_loop, prog, [state[i] for i in g], [seeds[i] for i in g], certs, progress, t0, check)
                   for g in groups]
        try:
            while not all(f.done() for f in futures):
                check_interrupt()
                wait(futures, timeout=0.2, return_when=FIRST_EXCEPTION)
                for f in futures:
                    if f.done() and f.exception() is not None:
                        raise f.exception()
        except BaseException:
            stop.set()
            wait(futures)
            raise
        results = [f.result() for f in futures]
    out_state, updates = [None] * len(seeds), np.zeros(len(seeds), np.int64)
    for g, (st, up) in zip(groups, results):
        for j, i in enumerate(g):
            out_state[i], updates[i] = st[j], up[j]
    return out_state, updates


def _loop(prog: _Program, state, seeds: list[_Seed], certs: dict, progress, t0: float, check=check_interrupt):
    """Step every seed's environment until each has run its episodes; returns the state and updates per seed.
    ``check()`` raises to stop (an interrupt)."""
    cfg, n = prog.cfg, len(seeds)
    per_update = cfg.safety_updates_per_step + cfg.updates_per_step
    updates = np.zeros(n, np.int64)
    d = prog.obs_dim
    empty = {"obs": np.zeros(d, np.float32), "act": np.int32(0), "rew": np.float32(0), "obs2": np.zeros(d, np.float32),
             "term": False, "failed": False, "g": np.float32(0), "g2": np.float32(0)}
    while True:
        check()
        pend = [s.pending if s.pending is not None else empty for s in seeds]
        add = np.array([s.pending is not None for s in seeds])
        if add.any():
            trans = {k: np.stack([np.asarray(p[k]) for p in pend]).astype(_DTYPES[k]) for k in empty}
            gamma = np.array([s.cfg.safety_gamma_at(min(s.ep, cfg.episodes - 1) if not s.done else cfg.episodes - 1)
                              for s in seeds], np.float32)
            state, (sums, learned) = prog.learn(state, trans, add, gamma)
            sums, learned = np.asarray(sums), np.asarray(learned)
            updates += learned * per_update
            for i, s in enumerate(seeds):
                if learned[i]:
                    s.loss_sum += sums[i]
                    s.loss_n += [cfg.safety_updates_per_step, cfg.updates_per_step, cfg.updates_per_step,
                                 cfg.updates_per_step]
                s.pending = None
            _episode_ends(prog, state, seeds, certs, progress, t0)
        if all(s.done for s in seeds):
            return state, updates
        obs = np.stack([s.obs for s in seeds]).astype(np.float32)
        thr = np.array([s.threshold for s in seeds], np.float32)
        explore = np.array([s.steps < cfg.learning_starts or (s.exploring and cfg.explore_nominal == "uniform")
                            for s in seeds], bool)
        state, acts, over = prog.act(state, obs, thr, explore)
        for i, s in enumerate(seeds):
            if not s.done and s.step(int(acts[i]), bool(over[i])):
                s.ended = True


def _episode_ends(prog: _Program, state, seeds: list[_Seed], certs: dict, progress, t0: float) -> None:
    """The seeds whose episode ended at the last step (its transition now learned from): log, monitor, reset."""
    cfg = prog.cfg
    ended = [s for s in seeds if s.ended]
    if not ended:
        return
    alpha = np.exp(prog.log_alpha(state))
    mon = [s for s in ended if "monitor" in certs and not s.exploring
           and ((s.ep + 1) % cfg.monitor_every == 0 or s.ep == cfg.episodes - 1)]
    q_mon = prog.q_max(state, certs["monitor"].states) if mon else None
    for s in ended:
        i = seeds.index(s)
        rec = {**s.record(t0, float(alpha[i])), "seed": s.cfg.seed}
        if s in mon:
            rec["monitor"] = monitor_record(q_mon[i], certs["monitor"], s.threshold)
            if cfg.adaptive_threshold and cfg.threshold_rule != "fixed":
                s.threshold = certified_threshold(q_mon[i], certs["monitor"], cfg.threshold_epsilon)["threshold"]
            s.starts.learn(q_mon[i], certs["monitor"], s.threshold)
        rec.pop("seed")
        s.log.append(rec)
        if progress is not None:
            progress({**rec, "seed": s.cfg.seed})
        s.ended = False
        s.slot += 1
        if s.slot >= len(s.plan):
            s.done = True
        else:
            s.ep, s.exploring = s.plan[s.slot]
            s._reset()


__all__ = ["agent_params", "default_mapping", "load_agent_params", "train_seeds"]
