"""Which Gymnasium environment belongs to which system, and the margin of its true (float64) state."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_IDS = {"cartpole": "CartPole-v1", "kart": "hjverify/Kart-v0"}


def make_env(system_name: str, max_episode_steps: int | None = None, render_mode=None):
    import hjverify  # noqa: F401  (registers hjverify/Kart-v0)

    from ..systems import get_system

    if system_name not in ENV_IDS:
        raise ValueError(f"no environment for system {system_name!r}; trainable systems: {', '.join(ENV_IDS)}")
    kw = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    env = gym.make(ENV_IDS[system_name], render_mode=render_mode, **kw)
    return env, get_system(system_name)


def true_state(env) -> np.ndarray:
    """The environment's internal float64 state (observations are float32)."""
    return np.asarray(env.unwrapped.state, dtype=np.float64)


def set_state(env, state) -> np.ndarray:
    """Put a freshly reset environment into ``state``; returns the observation."""
    u = env.unwrapped
    u.state = np.asarray(state, dtype=np.float64).copy()
    if hasattr(u, "steps_beyond_terminated"):
        u.steps_beyond_terminated = None
    return np.asarray(u.state, dtype=np.float32)


def obs_scale(system) -> np.ndarray:
    low, high, _ = system.default_domain()
    return np.maximum(np.abs(low), np.abs(high))


def margin_scale(system) -> float:
    from ..grid import Grid

    g = system.margin(Grid.for_system(system, 9).states())
    return float(np.max(np.abs(g)))
