"""The training loop: SAC proposes, the least-restrictive filter disposes, both critics learn from the replay."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..agent.agent import Agent
from ..agent.config import TrainConfig
from ..agent.networks import margin_scale, obs_scale
from ..evaluate.filter import least_restrictive
from ..evaluate.shield import SafetyShield
from ..progress import Stages
from ..safeio import atomic_path, check_interrupt
from ..systems.env import env_link
from .replay import ReplayBuffer
from .threshold import certified_threshold, closed_loop_threshold, monitor_record, training_certificates


@dataclass
class TrainingResult:
    system_name: str
    config: TrainConfig
    agent: Agent
    log: list[dict] = field(default_factory=list)  #: one record per episode
    seconds: float = 0.0
    env_steps: int = 0
    threshold_choice: dict = field(default_factory=dict)  #: the deployed threshold and how it was chosen
    gradient_updates: int = 0  #: minibatch updates made (safety critic and SAC); 0 means nothing was learned
    timing: dict = field(default_factory=dict)  #: wall seconds by stage

    @property
    def threshold_verified(self) -> bool | None:
        """Whether the closed-loop check of the threshold passed (None: the rule has no such check)."""
        return self.threshold_choice.get("verified")

    def warnings(self) -> list[str]:
        """What a user must not miss: no learning at all, a threshold whose check failed."""
        out = []
        if self.gradient_updates == 0:
            out.append(f"no gradient updates were made: updates start after {self.config.learning_starts} "
                       f"environment steps and once the replay holds batch_size = {self.config.batch_size} "
                       f"transitions, and this run had {self.env_steps} steps; train for more episodes")
        if self.threshold_verified is False:
            c = self.threshold_choice
            out.append(f"the threshold's closed-loop check failed: {c['failures']} of {c['episodes']} held-out "
                       f"episodes failed even at threshold {c['threshold']:.6g}; the filter is not verified")
        return out

    @property
    def threshold(self) -> float:
        """The threshold the trained filter is deployed with (the fixed one, or the certified rule's)."""
        return float(self.threshold_choice.get("threshold", self.config.threshold))

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> dict:
        ret = np.array([r["return"] for r in self.log])
        fails = np.array([r["failed"] for r in self.log])
        shield = np.array([r["shield_rate"] for r in self.log])
        k = min(10, len(ret))
        return {
            "system": self.system_name,
            "filter": self.config.filter,
            "seed": self.config.seed,
            "episodes": len(self.log),
            "env_steps": self.env_steps,
            "returns": ret.tolist(),
            "mean_return": float(ret.mean()),
            "mean_return_first10": float(ret[:k].mean()),
            "mean_return_last10": float(ret[-k:].mean()),
            "failures": int(fails.sum()),
            "shield_rate": float(np.sum([r["overrides"] for r in self.log]) / max(self.env_steps, 1)),
            "shield_rate_last10": float(shield[-k:].mean()),
            "seconds": self.seconds,
            "steps_per_second": self.steps_per_second,
            "gamma_safety_final": self.config.final_gamma_safety,
            "threshold": self.threshold,
            "threshold_choice": self.threshold_choice,
            "threshold_verified": self.threshold_verified,
            "gradient_updates": self.gradient_updates,
            "warnings": self.warnings(),
            "timing": self.timing,
            "monitor": [{"episode": r["episode"], **r["monitor"]} for r in self.log if "monitor" in r],
        }

    def write_log(self, path) -> None:
        """The per-episode records as JSON lines (written atomically)."""
        with atomic_path(path) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in self.log))

    def rows(self) -> list[tuple[str, object]]:
        """The labelled summary ``hjverify train`` prints."""
        s = self.summary()
        return [
            ("system", s["system"]), ("filter", s["filter"]), ("seed", s["seed"]), ("episodes", s["episodes"]),
            ("env steps", s["env_steps"]), ("mean return", s["mean_return"]),
            ("mean return, first 10", s["mean_return_first10"]), ("mean return, last 10", s["mean_return_last10"]),
            ("failures", s["failures"]), ("shield rate", s["shield_rate"]),
            ("final gamma_safety", s["gamma_safety_final"]),
            ("gradient updates", s["gradient_updates"]),
            ("threshold", f"{s['threshold']:.6g} ({_threshold_words(s)})"),
            ("training seconds", s["seconds"]), ("env steps / s", s["steps_per_second"]),
        ]


def _threshold_words(s: dict) -> str:
    rule, ok = s["threshold_choice"]["rule"], s["threshold_verified"]
    if ok is None:
        return rule
    c = s["threshold_choice"]
    return (f"{rule}: 0 of {c['episodes']} check episodes failed" if ok else
            f"{rule}: CHECK FAILED, {c['failures']} of {c['episodes']} check episodes failed")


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
        self.t0 = time.perf_counter()

    def _action(self, obs) -> tuple[int, bool]:
        """The nominal action, and what the filter (``lrsf``) makes of it: ``(action, overridden)``."""
        cfg, agent, fast = self.cfg, self.agent, self.fast
        if self.steps < cfg.learning_starts:
            a_nom = int(self.rng.integers(self.n_actions))
        else:
            a_nom = fast.act(obs, self.rng) if fast is not None else agent.act(obs, self.rng)
        if cfg.filter != "lrsf":
            return a_nom, False
        q = fast.q_safe(obs) if fast is not None else agent.q_safe(obs)
        return least_restrictive(q, a_nom, self.threshold)

    def episode(self, ep: int) -> dict:
        """One episode with the updates after every step; returns its log record."""
        cfg, env, system, link = self.cfg, self.env, self.system, self.link
        self.agent.gamma_safety = cfg.safety_gamma_at(ep)
        obs, _ = env.reset(seed=cfg.seed if ep == 0 else None)
        obs = link.observation(env, obs)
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
            if term or trunc:
                break
        return {"episode": ep, "return": ep_ret, "length": ep_len, "failed": failed,
                "truncated": bool(trunc) and not term, "overrides": overrides, "shield_rate": overrides / ep_len,
                "alpha": self.agent.alpha, "gamma_safety": self.agent.gamma_safety, "threshold": self.threshold,
                "env_steps": self.steps, "seconds": time.perf_counter() - self.t0,
                **{k: (float(np.mean(v)) if v else None) for k, v in losses.items()}}

    def monitor(self, ep: int, rec: dict) -> None:
        """Every ``monitor_every`` episodes: the audit's certified rates, and the adaptive threshold."""
        cfg, certs = self.cfg, self.certs
        if "monitor" in certs and ((ep + 1) % cfg.monitor_every == 0 or ep == cfg.episodes - 1):
            q_mon = _q_max(self.agent, certs["monitor"].states)
            rec["monitor"] = monitor_record(q_mon, certs["monitor"], self.threshold)
            if cfg.adaptive_threshold and cfg.threshold_rule != "fixed":
                self.threshold = certified_threshold(q_mon, certs["monitor"], cfg.threshold_epsilon)["threshold"]

    def threshold_choice(self) -> dict:
        """The deployed threshold: the fixed one, or the certified rule's (raised by the closed-loop check)."""
        cfg, certs = self.cfg, self.certs
        if "threshold" not in certs:
            return {"rule": "fixed", "threshold": float(cfg.threshold)}
        q_thr = _q_max(self.agent, certs["threshold"].states)
        choice = certified_threshold(q_thr, certs["threshold"], cfg.threshold_epsilon)
        if cfg.threshold_rule == "certified+closed-loop":
            loop = closed_loop_threshold(self.agent, self.system, choice["threshold"], q_thr, cfg.threshold_episodes,
                                         cfg.seed)
            choice = {**loop, "verified": loop["failures"] == 0, "certified": choice}
        return choice


def _train(system, cfg, progress, certificates, stages: Stages) -> TrainingResult:
    with stages("held-out certificates" if certificates is None else "setup"):
        run = _Run(system, cfg, certificates)
    res = TrainingResult(run.system.name, cfg, run.agent)
    with stages(f"training ({cfg.episodes} episodes)"):
        run.t0 = time.perf_counter()
        for ep in range(cfg.episodes):
            check_interrupt()
            rec = run.episode(ep)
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


@torch.no_grad()
def _q_max(agent, states: np.ndarray) -> np.ndarray:
    return agent.safety(torch.as_tensor(np.asarray(states), dtype=torch.float32)).max(dim=1).values.numpy()
