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


@dataclass
class TrainingResult:
    system_name: str
    config: TrainConfig
    agent: Agent
    log: list[dict] = field(default_factory=list)  #: one record per episode
    seconds: float = 0.0
    env_steps: int = 0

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
        }


def train(
    system_name: str, config: TrainConfig | None = None, *, progress: Callable[[dict], None] | None = None
) -> TrainingResult:
    """Train SAC (with the least-restrictive filter unless ``config.filter == "none"``) on the system's
    environment. ``progress(record)`` is called after each episode with its log record."""
    cfg = config or TrainConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    env, system = make_env(system_name, cfg.max_episode_steps)
    env.action_space.seed(cfg.seed)
    n_actions = int(env.action_space.n)
    obs_dim = int(env.observation_space.shape[0])
    agent = Agent(obs_dim, n_actions, cfg, obs_scale(system), margin_scale(system))
    buf = ReplayBuffer(obs_dim, cfg.buffer_size, rng)
    res = TrainingResult(system_name, cfg, agent)
    t0 = time.perf_counter()
    steps = 0
    for ep in range(cfg.episodes):
        check_interrupt()
        obs, _ = env.reset(seed=cfg.seed if ep == 0 else None)
        g = float(system.margin(true_state(env)))
        ep_ret, ep_len, overrides = 0.0, 0, 0
        losses: dict[str, list[float]] = {"q_loss": [], "policy_loss": [], "safety_loss": [], "entropy": []}
        failed = truncated = False
        while True:
            if steps < cfg.learning_starts:
                a_nom = int(rng.integers(n_actions))
            else:
                a_nom = agent.act(obs, rng)
            a = a_nom
            if cfg.filter == "lrsf":
                a, overridden = least_restrictive(agent.q_safe(obs), a_nom, cfg.threshold)
                overrides += int(overridden)
            obs2, r, term, trunc, _ = env.step(a)
            g2 = float(system.margin(true_state(env)))
            failed = bool(term) and g2 < 0
            buf.add(obs, a, r, obs2, term, failed, g, g2)
            steps += 1
            ep_ret += float(r)
            ep_len += 1
            if steps >= cfg.learning_starts and len(buf) >= cfg.batch_size:
                for _ in range(cfg.safety_updates_per_step):
                    losses["safety_loss"].append(agent.update_safety(buf.sample(cfg.batch_size)))
                for _ in range(cfg.updates_per_step):
                    for k, v in agent.update_sac(buf.sample(cfg.batch_size)).items():
                        losses[k].append(v)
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
            "env_steps": steps,
            "seconds": time.perf_counter() - t0,
            **{k: (float(np.mean(v)) if v else None) for k, v in losses.items()},
        }
        res.log.append(rec)
        if progress is not None:
            progress(rec)
    res.seconds = time.perf_counter() - t0
    res.env_steps = steps
    env.close()
    return res
