"""Gymnasium: the bridge between a system and its environment.

:class:`EnvLink` is the one place hjverify touches a system's environment — to make it, read and set its exact
state, turn an action index into the environment's action, and decide whether a step failed. Witness replay, the
shield, the closed loop, the audit and training all go through it, and through the wrappers on the environment
(an ``ActionWrapper`` of yours is respected: actions are passed to the outermost ``step``).

The default link fits an environment that keeps its state in ``env.unwrapped.state`` (the system's state
vector, float64, in :attr:`System.state_vars` order), takes the action index itself on a ``Discrete`` action
space or the row ``System.actions[index]`` on a ``Box`` one, and has failed exactly when the system's margin is
negative (``g(state) < 0``; an environment that also terminates then, like CartPole-v1, agrees). What a learner
and a critic see is the environment's observation (as float32) where it has the state's layout, else the state.
A system whose environment differs names a subclass in ``System.env_link = "module:Class"`` and overrides what
differs (``systems/pendulum.py`` is an example).

* :func:`env_link` — the link of a system; :func:`make_env` — ``gymnasium.make`` of its environment;
* :func:`true_state`, :func:`set_state` — the exact state of an environment, through the default link;
* :func:`register_envs` — registers the environments hjverify's systems declare (``System.env_entry_point``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..entrypoints import load
from ..errors import InputError
from .base import System
from .registry import get_system, loaded_classes, register_env, trainable


class EnvLink:
    """How hjverify reads and drives the environment of ``system`` (see the module docstring). Subclass it and
    override what differs; every method gets the environment as the user made it (wrappers included)."""

    def __init__(self, system: System):
        self.system = system

    def make(self, max_episode_steps: int | None = None, render_mode=None) -> gym.Env:
        """``gymnasium.make(System.env_id)`` with its own time limit, or ``max_episode_steps``."""
        register_env(type(self.system))
        kw = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
        try:
            return gym.make(self.system.env_id, render_mode=render_mode, **kw)
        except (ImportError, AttributeError, gym.error.Error) as exc:  # a wrong entry point, an unknown id
            entry = getattr(type(self.system), "env_entry_point", None)
            raise InputError(f"cannot make the environment {self.system.env_id!r} of system {self.system.name!r}"
                             f"{f' (entry point {entry!r})' if entry else ''}: {type(exc).__name__}: {exc}",
                             param="system") from None

    def state(self, env) -> np.ndarray:
        """The environment's exact state as a float64 vector in the system's layout."""
        try:
            state = env.unwrapped.state
        except AttributeError:
            raise InputError(f"the environment of system {self.system.name!r} ({type(env.unwrapped).__name__}) "
                             "keeps no .state, which the default link reads; give the system a link of its own "
                             "(System.env_link = 'module:Class', an EnvLink subclass: systems/pendulum.py is an "
                             "example)", param="system") from None
        return np.array(state, dtype=np.float64).reshape(self.system.state_dim)

    def set_state(self, env, state) -> np.ndarray:
        """Put a freshly reset environment into ``state``; returns what the learner sees there."""
        u = env.unwrapped
        u.state = np.asarray(state, dtype=np.float64).copy()
        if hasattr(u, "steps_beyond_terminated"):
            u.steps_beyond_terminated = None
        return np.asarray(u.state, dtype=np.float32)

    def action(self, env, index: int):
        """The environment's action for action index ``index``."""
        space = env.action_space
        if isinstance(space, gym.spaces.Discrete):
            return int(index)
        if isinstance(space, gym.spaces.Box):
            return np.asarray(self.system.actions[int(index)], dtype=space.dtype).reshape(space.shape)
        raise InputError(f"the environment's action space {space} is neither Discrete nor Box; give the system an "
                         "EnvLink (System.env_link) whose action() maps an action index to it", param="env")

    def failed(self, env, terminated: bool) -> bool:
        """Whether the step that just ran failed: the system's margin is negative at the new state."""
        return bool(self.system.margin(self.state(env)) < 0)

    def observation(self, env, obs) -> np.ndarray:
        """What a learner and a critic see after a step that returned ``obs``: ``obs`` as float32 where it has the
        state's layout, else the state itself (critics are functions of the state)."""
        o = np.asarray(obs, dtype=np.float32)
        if o.shape == (self.system.state_dim,):
            return o
        return self.state(env).astype(np.float32)

    def step(self, env, index: int):
        """One step of action index ``index`` through the wrappers: ``(observation, reward, failed, done)``, with
        ``done`` when the episode ends (a failure, a termination or the time limit)."""
        obs, reward, terminated, truncated, _ = env.step(self.action(env, index))
        failed = self.failed(env, terminated)
        return self.observation(env, obs), float(reward), failed, bool(failed or terminated or truncated)


def env_link(system) -> EnvLink:
    """The :class:`EnvLink` of ``system`` (a System or a name): its ``System.env_link`` class, or the default."""
    if not isinstance(system, System):
        system = get_system(system)
    if system.env_id is None:
        raise InputError(f"system {system.name!r} has no environment; systems with one: {', '.join(trainable())}",
                         param="system")
    if system.env_link is None:
        return EnvLink(system)
    cls = load(system.env_link, f"env_link of {system.name}", param="system")
    if not (isinstance(cls, type) and issubclass(cls, EnvLink)):
        raise InputError(f"the env_link of {system.name} ({system.env_link}) is not an EnvLink subclass",
                         param="system")
    return cls(system)


def make_env(system, max_episode_steps: int | None = None, render_mode=None):
    """``(env, system)``: the environment of ``system`` (a :class:`System` or a name) made by its link, with its
    default time limit or ``max_episode_steps``."""
    link = env_link(system)
    return link.make(max_episode_steps, render_mode), link.system


def true_state(env) -> np.ndarray:
    """The environment's internal float64 state (observations are float32), by the default link's rule."""
    return np.asarray(env.unwrapped.state, dtype=np.float64)


def set_state(env, state) -> np.ndarray:
    """Put a freshly reset environment into ``state`` (the default link's rule); returns the observation."""
    u = env.unwrapped
    u.state = np.asarray(state, dtype=np.float64).copy()
    if hasattr(u, "steps_beyond_terminated"):
        u.steps_beyond_terminated = None
    return np.asarray(u.state, dtype=np.float32)


def register_envs() -> None:
    """Register the environment of every registered system that names one (``System.env_entry_point``) with
    Gymnasium, under its ``env_id`` and with its episode length; nothing is imported until it is made.
    ``import hjverify`` calls it for the systems whose classes are loaded (the built-in ones); ``register(MyClass)``
    registers its class's environment at once, and :meth:`EnvLink.make` its own system's on first use."""
    for cls in loaded_classes():
        register_env(cls)


__all__ = ["EnvLink", "env_link", "make_env", "register_envs", "set_state", "true_state"]
