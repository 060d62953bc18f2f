"""A least-restrictive shield that cannot fail: ``SafetyShield(env)`` for the environment of a system.

The shield carries a verified witness: a plan of actions that survives the episode's remaining steps from the
current exact float64 state (checked by exact simulation, :meth:`System.step_exact`). At each step it takes the
nominal action ``a`` if, from the successor ``f(s, a)``, a backup survives the remaining steps — the successor
lies in the system's certified invariant set, or the backup policy's exact rollout from it survives (and the
rollout becomes the new plan); otherwise it takes the plan's next action. So from a start with a witness the
episode never fails (the predictive safety filter of Wabersich & Zeilinger, made exact by the discrete
dynamics). Without a witness at the start it passes the nominal action through and says so in ``info``.

``info["shield"]`` holds ``guaranteed`` (a witness is held), ``overridden`` (this step's nominal action was
replaced), ``remaining`` (steps left in the episode), ``mode`` and, after a step, ``action`` (the action executed).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..cache import DiskCache
from ..certify import certify_states, strategy_for
from ..certify.strategy import Strategy
from ..errors import InputError
from ..systems import available, get_system
from ..systems.env import set_state


def _system_for(env):
    spec_id = env.spec.id if env.spec is not None else None
    for name in available():
        system = get_system(name)
        if system.env_id is not None and system.env_id == spec_id:
            return system
    raise InputError(f"SafetyShield supports the environments of hjverify's systems, not {spec_id!r}",
                     param="env")


class SafetyShield(gym.Wrapper):
    """Least-restrictive shield with a witness (see the module docstring).

    Args:
        env: a ``gymnasium.make`` environment of a system (CartPole-v1 or hjverify/Kart-v0).
        strategy: the :class:`~hjverify.certify.strategy.Strategy` whose certified invariant set and backup
            policies the shield uses (default: the system's own, e.g. CartPole's invariant ellipsoid with
            bang-bang LQR backups, the kart's inner viability kernel), built on ``cache``.
        horizon: steps of an episode (default: the environment's time limit).
        cache: where the strategy finds its viability kernel or proof (default: :class:`hjverify.cache.DiskCache`).
    """

    def __init__(self, env: gym.Env, strategy: Strategy | None = None, horizon: int | None = None, *,
                 cache=None):
        super().__init__(env)
        self.system = _system_for(env)
        limit = env.spec.max_episode_steps if env.spec is not None else None
        self.horizon = int(horizon or limit or self.system.episode_steps)
        self.cache = cache if cache is not None else DiskCache()
        strategy = strategy if strategy is not None else strategy_for(self.system, self.cache)
        self.strategy = strategy
        self.invariant = strategy.invariant_set()
        self.backups = strategy.backup_policies()
        self._plan: list[int] | None = None  # actions of the held witness (None: none held)
        self._t = 0
        self.overrides = 0
        self.steps = 0

    # -- exact simulation -----------------------------------------------------------------------------------
    def _state(self) -> np.ndarray:
        return np.asarray(self.env.unwrapped.state, dtype=np.float64).copy()

    def _failed(self, s) -> bool:
        return bool(self.system.margin(s) < 0)

    def _backup_plan(self, s: np.ndarray, steps: int) -> list[int] | None:
        """A plan that survives ``steps`` steps from ``s`` (exact), or None: the invariant set's policy once the
        state is in it, else each backup policy in turn until it reaches the set or survives."""
        if self._failed(s):
            return None
        inside = self.invariant.contains_one
        if steps <= 0 or inside(s):
            return []  # in the invariant set: its own action at every step
        for policy in self.backups:
            x, plan = s, []
            for _ in range(steps):
                if inside(x):
                    return plan
                a = policy.one(x)
                x = self.system.step_exact(x, a)
                if self._failed(x):
                    break
                plan.append(a)
            else:
                return plan
        return None

    def _next_plan_action(self, s: np.ndarray) -> int:
        if self._plan:
            return self._plan[0]
        return self.invariant.action_one(s)  # an empty plan means "inside the invariant set"

    # -- gymnasium API --------------------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        """Reset the environment (``options={"state": s}`` starts from the exact state ``s``, for any of the
        supported environments) and look for a witness for the whole episode."""
        options = dict(options or {})
        start = options.pop("state", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if start is not None:
            obs = set_state(self.env, start)
        self._t = 0
        self._plan = self._backup_plan(self._state(), self.horizon)
        if self._plan is None:
            self._plan = self._search(self._state(), self.horizon)
        info = dict(info)
        info["shield"] = self._info(False)
        return obs, info

    def _search(self, s: np.ndarray, steps: int) -> list[int] | None:
        """A witness for ``steps`` steps by the certifier's search (used at reset when the backups fail)."""
        cert = certify_states(self.system, s[None], steps, strategy=self.strategy)
        if cert.verdict[0] != 1 or cert.witness_actions is None:
            return None
        return [int(a) for a in cert.witness_actions[0]]

    def step(self, action):
        s = self._state()
        remaining = self.horizon - self._t
        overridden = False
        if self._plan is not None:
            a = int(action)
            plan_a = self._next_plan_action(s)
            if a == plan_a:
                self._plan = self._plan[1:] if self._plan else []
            else:
                new = self._backup_plan(self.system.step_exact(s, a), remaining - 1)
                if new is not None:
                    self._plan = new
                else:
                    a, overridden = plan_a, True
                    self._plan = self._plan[1:] if self._plan else []
            action = a
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        self.steps += 1
        self.overrides += int(overridden)
        info = dict(info)
        info["shield"] = {**self._info(overridden), "action": int(action)}
        return obs, reward, terminated, truncated, info

    def _info(self, overridden: bool) -> dict:
        guaranteed = self._plan is not None
        return {"guaranteed": guaranteed, "overridden": overridden, "remaining": self.horizon - self._t,
                "mode": "witness" if guaranteed else "pass-through: no witness for this start"}
