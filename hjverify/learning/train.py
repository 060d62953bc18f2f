"""The training loop: SAC proposes, the least-restrictive filter disposes, both critics learn from the replay."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from ..agent.agent import Agent
from ..agent.config import TrainConfig
from ..agent.networks import margin_scale, obs_scale
from ..evaluate.filter import least_restrictive
from ..evaluate.shield import SafetyShield
from ..progress import Stages
from ..safeio import check_interrupt
from ..systems.env import env_link
from .jax_train import train_seeds
from .replay import ReplayBuffer
from .result import TrainingResult
from .starts import Starts
from .threshold import (
    agent_q_max,
    certified_threshold,
    choose_threshold,
    monitor_record,
    training_certificates,
)


def train(
    system, config: TrainConfig | None = None, *, progress: Callable[[dict], None] | None = None,
    certificates: dict | None = None, stages: Stages | None = None,
) -> TrainingResult:
    """Train SAC on the environment of ``system`` (a System or a name), behind the least-restrictive filter on the learned critic
    (``filter="lrsf"``), the certified shield (``"shield"``) or nothing (``"none"``). ``progress(record)`` is called
    after each episode with its log record. ``certificates`` (from :func:`training_certificates`) can be passed to
    share them between runs; otherwise they are loaded or computed as the configuration needs. ``stages`` (a
    :class:`~hjverify.progress.Stages`) is told each stage as it starts; the result's ``timing`` has them all."""
    from threadpoolctl import threadpool_limits

    cfg = config or TrainConfig()
    if cfg.updates == "jax":  # the compiled trainer (one seed here; train_seeds trains several together)
        return train_seeds(system, [cfg], progress=progress, certificates=certificates, stages=stages)[0]
    with threadpool_limits(limits=cfg.torch_threads):  # the numpy updates: BLAS threads only cost here
        return _train(system, cfg, progress, certificates, stages if stages is not None else Stages(False))


class _Run:
    """One training run's state: the environment, the agent and its updates, the replay, the filter's threshold."""

    def __init__(self, system, cfg: TrainConfig, certificates):
        torch.manual_seed(cfg.seed)
        self.cfg, self.rng = cfg, np.random.default_rng(cfg.seed)
        self.link = env_link(system)
        self.system = self.link.system
        self.env = self.link.make(cfg.max_episode_steps)
        if cfg.filter == "shield":
            self.env = SafetyShield(self.env, system=self.system)
        self.certs = certificates if certificates is not None else training_certificates(self.system, cfg)
        self.env.action_space.seed(cfg.seed)
        self.n_actions = self.system.n_actions
        obs_dim = self.system.state_dim
        self.agent = Agent(obs_dim, self.n_actions, cfg, obs_scale(self.system), margin_scale(self.system))
        self.fast = self.agent.numpy_updates() if cfg.updates == "numpy" else None
        self.buf = ReplayBuffer(obs_dim, cfg.buffer_size, self.rng)
        self.steps = 0
        self.updates = 0
        self.threshold = float(cfg.threshold)  # the filter's threshold now (the adaptive rule moves it)
        self.starts = Starts(self.system, self.link, cfg)
        self.exploring = False  #: whether the episode under way is an exploring one
        self.t0 = time.perf_counter()

    def _action(self, obs) -> tuple[int, bool]:
        """The nominal action, and what the filter (``lrsf``) makes of it: ``(action, overridden)``."""
        cfg, agent, fast = self.cfg, self.agent, self.fast
        if self.steps < cfg.learning_starts or (self.exploring and cfg.explore_nominal == "uniform"):
            a_nom = int(self.rng.integers(self.n_actions))
        else:
            a_nom = fast.act(obs, self.rng) if fast is not None else agent.act(obs, self.rng)
        if cfg.filter != "lrsf":
            return a_nom, False
        q = fast.q_safe(obs) if fast is not None else agent.q_safe(obs)
        return least_restrictive(q, a_nom, self.threshold)

    def episode(self, ep: int, exploring: bool = False) -> dict:
        """One episode of training episode ``ep`` (or an exploring one after it) with the updates after every
        step; returns its log record."""
        cfg, env, system, link = self.cfg, self.env, self.system, self.link
        self.agent.gamma_safety = cfg.safety_gamma_at(ep)
        obs, _ = env.reset(seed=cfg.seed if ep == 0 and not exploring else None)
        obs, start = self.starts.begin(env, exploring, link.observation(env, obs))
        self.exploring = exploring
        g = float(system.margin(link.state(env)))
        ep_ret, ep_len, overrides = 0.0, 0, 0
        losses: dict[str, list[float]] = {"q_loss": [], "policy_loss": [], "safety_loss": [], "entropy": []}
        while True:
            a, overridden = self._action(obs)
            obs2, r, term, trunc, info = env.step(a if cfg.filter == "shield" else link.action(env, a))
            if cfg.filter == "shield":
                a, overridden = info["shield"]["action"], info["shield"]["overridden"]
            overrides += int(overridden)
            obs2 = link.observation(env, obs2)
            g2 = float(system.margin(link.state(env)))
            failed = link.failed(env, term)
            term = bool(term) or failed  # failure is terminal: the safety target bootstraps from g there
            self.buf.add(obs, a, r, obs2, term, failed, g, g2)
            self.steps += 1
            ep_ret += float(r)
            ep_len += 1
            if self.steps >= cfg.learning_starts and len(self.buf) >= cfg.batch_size:
                _updates(self.agent, self.fast, self.buf, cfg, losses)
                self.updates += cfg.safety_updates_per_step + cfg.updates_per_step
            obs, g = obs2, g2
            trunc = bool(trunc) or (exploring and ep_len >= cfg.explore_steps)
            if term or trunc:
                break
        return {"episode": ep, "start": start, "return": ep_ret, "length": ep_len, "failed": failed,
                "truncated": bool(trunc) and not term, "overrides": overrides, "shield_rate": overrides / ep_len,
                "alpha": self.agent.alpha, "gamma_safety": self.agent.gamma_safety, "threshold": self.threshold,
                "env_steps": self.steps, "seconds": time.perf_counter() - self.t0,
                **{k: (float(np.mean(v)) if v else None) for k, v in losses.items()}}

    def monitor(self, ep: int, rec: dict) -> None:
        """Every ``monitor_every`` episodes: the audit's certified rates, and the adaptive threshold."""
        cfg, certs = self.cfg, self.certs
        if "monitor" in certs and ((ep + 1) % cfg.monitor_every == 0 or ep == cfg.episodes - 1):
            q_mon = agent_q_max(self.agent, certs["monitor"].states)
            rec["monitor"] = monitor_record(q_mon, certs["monitor"], self.threshold)
            if cfg.adaptive_threshold and cfg.threshold_rule != "fixed":
                self.threshold = certified_threshold(q_mon, certs["monitor"], cfg.threshold_epsilon)["threshold"]
            self.starts.learn(q_mon, certs["monitor"], self.threshold)

    def threshold_choice(self) -> dict:
        """The deployed threshold: the fixed one, or the certified rule's (raised by the closed-loop check)."""
        return choose_threshold(self.agent, self.system, self.cfg, self.certs)


def _train(system, cfg, progress, certificates, stages: Stages) -> TrainingResult:
    with stages("held-out certificates" if certificates is None else "setup"):
        run = _Run(system, cfg, certificates)
    res = TrainingResult(run.system.name, cfg, run.agent)
    with stages(f"training ({cfg.episodes} episodes)"):
        run.t0 = time.perf_counter()
        for ep, exploring in run.starts.plan():
            check_interrupt()
            rec = run.episode(ep, exploring)
            if not exploring:
                run.monitor(ep, rec)
            res.log.append(rec)
            if progress is not None:
                progress(rec)
        res.seconds = time.perf_counter() - run.t0
    res.env_steps, res.gradient_updates = run.steps, run.updates
    with stages("threshold (certified rule and closed-loop check)"):
        res.threshold_choice = run.threshold_choice()
    run.env.close()
    res.timing = stages.timing()
    return res


def _updates(agent, fast, buf, cfg, losses) -> None:
    """One environment step's gradient updates: the safety critic's, then SAC's."""
    if fast is not None:
        for _ in range(cfg.safety_updates_per_step):
            losses["safety_loss"].append(fast.safety_step(buf.sample_numpy(cfg.batch_size), agent.gamma_safety))
        for _ in range(cfg.updates_per_step):
            for k, v in fast.sac_step(buf.sample_numpy(cfg.batch_size)).items():
                losses[k].append(v)
        return
    for _ in range(cfg.safety_updates_per_step):
        losses["safety_loss"].append(agent.update_safety(buf.sample(cfg.batch_size)))
    for _ in range(cfg.updates_per_step):
        for k, v in agent.update_sac(buf.sample(cfg.batch_size)).items():
            losses[k].append(v)
