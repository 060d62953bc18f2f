"""The training loop: SAC proposes, the least-restrictive filter disposes, both critics learn from the replay."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..envs import make_env, true_state
from ..safeio import check_interrupt
from .agent import Agent
from .config import TrainConfig
from .filter import least_restrictive
from .networks import margin_scale, obs_scale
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
            "monitor": [{"episode": r["episode"], **r["monitor"]} for r in self.log if "monitor" in r],
        }


def train(
    system_name: str, config: TrainConfig | None = None, *, progress: Callable[[dict], None] | None = None,
    certificates: dict | None = None,
) -> TrainingResult:
    """Train SAC on the system's environment, behind the least-restrictive filter on the learned critic
    (``filter="lrsf"``), the certified shield (``"shield"``) or nothing (``"none"``). ``progress(record)`` is called
    after each episode with its log record. ``certificates`` (from :func:`training_certificates`) can be passed to
    share them between runs; otherwise they are loaded or computed as the configuration needs."""
    from threadpoolctl import threadpool_limits

    cfg = config or TrainConfig()
    with threadpool_limits(limits=cfg.torch_threads):  # the numpy updates: BLAS threads only cost here
        return _train(system_name, cfg, progress, certificates)


def _train(system_name, cfg, progress, certificates) -> TrainingResult:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    env, system = make_env(system_name, cfg.max_episode_steps)
    if cfg.filter == "shield":
        from ..shield import SafetyShield

        env = SafetyShield(env)
    certs = certificates if certificates is not None else training_certificates(system, cfg)
    env.action_space.seed(cfg.seed)
    n_actions = int(env.action_space.n)
    obs_dim = int(env.observation_space.shape[0])
    agent = Agent(obs_dim, n_actions, cfg, obs_scale(system), margin_scale(system))
    fast = agent.numpy_updates() if cfg.updates == "numpy" else None
    buf = ReplayBuffer(obs_dim, cfg.buffer_size, rng)
    res = TrainingResult(system_name, cfg, agent)
    t0 = time.perf_counter()
    steps = 0
    threshold = float(cfg.threshold)  # the filter's threshold now (the adaptive rule moves it)
    for ep in range(cfg.episodes):
        check_interrupt()
        agent.gamma_safety = cfg.safety_gamma_at(ep)
        obs, _ = env.reset(seed=cfg.seed if ep == 0 else None)
        g = float(system.margin(true_state(env)))
        ep_ret, ep_len, overrides = 0.0, 0, 0
        losses: dict[str, list[float]] = {"q_loss": [], "policy_loss": [], "safety_loss": [], "entropy": []}
        failed = truncated = False
        while True:
            if steps < cfg.learning_starts:
                a_nom = int(rng.integers(n_actions))
            else:
                a_nom = fast.act(obs, rng) if fast is not None else agent.act(obs, rng)
            a = a_nom
            if cfg.filter == "lrsf":
                q = fast.q_safe(obs) if fast is not None else agent.q_safe(obs)
                a, overridden = least_restrictive(q, a_nom, threshold)
                overrides += int(overridden)
            obs2, r, term, trunc, info = env.step(a)
            if cfg.filter == "shield":
                a = info["shield"]["action"]
                overrides += int(info["shield"]["overridden"])
            g2 = float(system.margin(true_state(env)))
            failed = bool(term) and g2 < 0
            buf.add(obs, a, r, obs2, term, failed, g, g2)
            steps += 1
            ep_ret += float(r)
            ep_len += 1
            if steps >= cfg.learning_starts and len(buf) >= cfg.batch_size:
                _updates(agent, fast, buf, cfg, losses)
            obs, g = obs2, g2
            if term or trunc:
                truncated = bool(trunc) and not term
                break
        rec = {
            "episode": ep,
            "return": ep_ret,
            "length": ep_len,
            "failed": failed,
            "truncated": truncated,
            "overrides": overrides,
            "shield_rate": overrides / ep_len,
            "alpha": agent.alpha,
            "gamma_safety": agent.gamma_safety,
            "threshold": threshold,
            "env_steps": steps,
            "seconds": time.perf_counter() - t0,
            **{k: (float(np.mean(v)) if v else None) for k, v in losses.items()},
        }
        if "monitor" in certs and ((ep + 1) % cfg.monitor_every == 0 or ep == cfg.episodes - 1):
            q_mon = _q_max(agent, certs["monitor"].states)
            rec["monitor"] = monitor_record(q_mon, certs["monitor"], threshold)
            if cfg.adaptive_threshold and cfg.threshold_rule != "fixed":
                threshold = certified_threshold(q_mon, certs["monitor"], cfg.threshold_epsilon)["threshold"]
        res.log.append(rec)
        if progress is not None:
            progress(rec)
    res.seconds = time.perf_counter() - t0
    res.env_steps = steps
    if "threshold" in certs:
        q_thr = _q_max(agent, certs["threshold"].states)
        res.threshold_choice = certified_threshold(q_thr, certs["threshold"], cfg.threshold_epsilon)
        if cfg.threshold_rule == "certified+closed-loop":
            res.threshold_choice = {**closed_loop_threshold(agent, system, res.threshold_choice["threshold"], q_thr,
                                                            cfg.threshold_episodes, cfg.seed),
                                    "certified": res.threshold_choice}
    else:
        res.threshold_choice = {"rule": "fixed", "threshold": float(cfg.threshold)}
    env.close()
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
