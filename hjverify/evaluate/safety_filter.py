"""``SafetyFilter(env, critic)``: the least-restrictive filter on a learned critic, as a Gymnasium wrapper.

The sibling of :class:`hjverify.evaluate.shield.SafetyShield`, and like it linked to the environment through the
critic's system's :class:`~hjverify.systems.env.EnvLink`: the critic sees the state, the action space is
``Discrete(n_actions)``. At each step it executes the agent's action if the critic
says ``Q(s, a) > threshold`` and ``argmax_a Q(s, a)`` otherwise. Unlike the shield it promises nothing: it is as
good as the critic (``hjverify audit`` measures how good). ``info["filter"]`` holds ``overridden``, ``action`` (the
action executed) and ``q`` (the critic's values at the step's state); ``overrides`` / ``steps`` count them.

    >>> import gymnasium as gym
    >>> from hjverify import SafetyFilter
    >>> env = SafetyFilter(gym.make("CartPole-v1"), "reports/train/cartpole_lrsf_seed0.pt")  # doctest: +SKIP
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..errors import InputError
from ..systems.env import env_link
from .critics import Critic, load_critic
from .filter import least_restrictive


class SafetyFilter(gym.Wrapper):
    def __init__(self, env: gym.Env, critic, threshold: float | None = None, *, system: str | None = None,
                 gamma: float | None = None):
        """``critic``: a :class:`~hjverify.critics.Critic` or the path of one (an hjverify checkpoint or an ONNX
        file, loaded without running code from it; ``system`` / ``gamma`` for an ONNX file that does not say).
        ``threshold``: default the critic's own (the checkpoint's deployed threshold)."""
        super().__init__(env)
        if not isinstance(critic, Critic):
            critic = load_critic(critic, system, gamma)
        n = getattr(env.action_space, "n", None)
        if critic.n_actions != critic.system.n_actions or (n is not None and int(n) != critic.n_actions):
            raise InputError(f"the critic has {critic.n_actions} actions, the environment's action space is "
                             f"{env.action_space}", param="critic")
        spec_id = env.spec.id if env.spec is not None else None
        if spec_id is not None and critic.system.env_id is not None and spec_id != critic.system.env_id:
            raise InputError(f"the critic is for {critic.system.name}, whose environment is {critic.system.env_id}, "
                             f"not {spec_id}", param="critic")
        self.link = env_link(critic.system)  # the critic sees the state; action indices become env actions
        self.action_space = gym.spaces.Discrete(critic.n_actions)
        self.critic = critic
        self.threshold = float(critic.threshold if threshold is None else threshold)
        if not np.isfinite(self.threshold):
            raise InputError(f"threshold {threshold!r} is not a finite number", param="threshold")
        self._obs = None
        self.steps = self.overrides = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._obs = self.link.observation(self.env, obs)
        return obs, info

    def step(self, action):
        q = self.critic(self._obs[None])[0]
        executed, overridden = least_restrictive(q, int(action), self.threshold)
        obs, reward, terminated, truncated, info = self.env.step(self.link.action(self.env, executed))
        self._obs = self.link.observation(self.env, obs)
        self.steps += 1
        self.overrides += int(overridden)
        info = dict(info)
        info["filter"] = {"overridden": overridden, "action": int(executed), "q": q.tolist()}
        return obs, reward, terminated, truncated, info
