"""Gymnasium: the bridge between a system and its environment.

* :func:`make_env` — ``gymnasium.make`` of a system's environment (``System.env_id``), with its time limit;
* :func:`true_state`, :func:`set_state` — the environment's exact float64 state (observations are float32) and
  how to put a freshly reset environment into a given state;
* :func:`register_envs` — registers the environments hjverify's systems declare (``System.env_entry_point``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..errors import InputError
from .base import System
from .registry import get_system, loaded_classes, trainable


def make_env(system, max_episode_steps: int | None = None, render_mode=None):
    """``(env, system)``: ``gymnasium.make`` of the environment of ``system`` (a :class:`System` or a name), with
    its default time limit or ``max_episode_steps``."""
    if not isinstance(system, System):
        system = get_system(system)
    system_name = system.name
    if system.env_id is None:
        raise InputError(f"system {system_name!r} has no environment; systems with one: {', '.join(trainable())}",
                         param="system")
    _register(type(system))
    kw = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    return gym.make(system.env_id, render_mode=render_mode, **kw), system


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


def register_envs() -> None:
    """Register the environment of every registered system that names one (``System.env_entry_point``) with
    Gymnasium, under its ``env_id`` and with its episode length; nothing is imported until it is made. Gymnasium
    ``import hjverify`` calls it for the systems whose classes are loaded (the built-in ones and those registered as
    classes); :func:`make_env` registers its own system's environment on first use."""
    for cls in loaded_classes():
        _register(cls)


def _register(cls) -> None:
    if cls.env_id is not None and cls.env_entry_point is not None and cls.env_id not in gym.registry:
        gym.register(id=cls.env_id, entry_point=cls.env_entry_point, max_episode_steps=cls.episode_steps)
