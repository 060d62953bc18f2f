"""A least-restrictive shield that cannot fail: ``SafetyShield(env)`` for the environment of a system.

The shield carries a verified witness: a plan of actions that survives the episode's remaining steps from the
current exact float64 state (checked by exact simulation, :meth:`System.step_exact`). At each step it takes the
nominal action ``a`` if, from the successor ``f(s, a)``, a backup survives the remaining steps — the successor
lies in the system's certified invariant set, or the backup policy's exact rollout from it survives (and the
rollout becomes the new plan); otherwise it takes the plan's next action. So from a start with a witness the
episode never fails (the predictive safety filter of Wabersich & Zeilinger, made exact by the discrete
dynamics). Without a witness at the start it passes the nominal action through and says so in ``info``.

``info["shield"]`` holds ``guaranteed`` (a witness is held), ``overridden`` (this step's nominal action was
replaced), ``remaining`` (steps left in the episode), ``mode`` and, after a step, ``action`` (the action index
executed) and ``failed`` (the step failed: the system's margin is negative; never while a witness is held).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..cache import DiskCache
from ..certify import certify_states, strategy_for
from ..certify.strategy import Strategy
from ..errors import InputError
from ..systems import System, available, get_system, system_class
from ..systems.env import env_link


def _system_for(env, system):
    """The system of ``env``: the one given (a System or a name), else the registered system whose ``env_id`` is
    the environment's id."""
    if system is not None:
        return system if isinstance(system, System) else get_system(system)
    spec_id = env.spec.id if env.spec is not None else None
    for name in available():
        cls = system_class(name)
        if cls.env_id is not None and cls.env_id == spec_id:
            return get_system(name)
    raise InputError(f"SafetyShield does not know the system of environment {spec_id!r}; pass system=... (a "
                     "registered name, a module:Class or a System)", param="env")


class SafetyShield(gym.Wrapper):
    """Least-restrictive shield with a witness (see the module docstring).

    Its action space is ``Discrete(system.n_actions)``: the nominal action is an action index, which the
    system's :class:`~hjverify.systems.env.EnvLink` turns into the environment's action.

    Args:
        env: the environment of a system (``gymnasium.make(...)``, with any wrappers of yours).
        strategy: the :class:`~hjverify.certify.strategy.Strategy` whose certified invariant set and backup
            policies the shield uses (default: the system's own, e.g. CartPole's invariant ellipsoid with
            bang-bang LQR backups, the kart's inner viability kernel), built on ``cache``.
        horizon: steps of an episode (default: the environment's time limit, else the system's episode).
        system: the environment's system (default: the registered system whose ``env_id`` the environment has).
        cache: where the strategy finds its viability kernel or proof (default: :class:`hjverify.cache.DiskCache`).
    """

    def __init__(self, env: gym.Env, strategy: Strategy | None = None, horizon: int | None = None, *,
                 system=None, cache=None):
        super().__init__(env)
        self.system = _system_for(env, system)
        self.link = env_link(self.system)
        limit = env.spec.max_episode_steps if env.spec is not None else None
        self.horizon = int(horizon or limit or self.system.episode_steps or 0)
        if self.horizon < 1:
            raise InputError("the shield needs an episode length: pass horizon=...", param="horizon")
        self.action_space = gym.spaces.Discrete(self.system.n_actions)
        self.cache = cache if cache is not None else DiskCache()
        self.strategy = strategy if strategy is not None else strategy_for(self.system, self.cache)
        self.invariant = self.strategy.invariant_set()
        self.backups = self.strategy.backup_policies()
        self._plan: list[int] | None = None  # actions of the held witness (None: none held)
        self._t = 0
        self.overrides = 0
        self.steps = 0

    # -- exact simulation -----------------------------------------------------------------------------------
    def _state(self) -> np.ndarray:
        return self.link.state(self.env).copy()

    def _failed(self, s) -> bool:
        return bool(self.system.margin(s) < 0)

    def _inside(self, s) -> bool:
        return self.invariant is not None and self.invariant.contains_one(s)

    def _backup_plan(self, s: np.ndarray, steps: int) -> list[int] | None:
        """A plan that survives ``steps`` steps from ``s`` (exact), or None: the invariant set's policy once the
        state is in it (an empty plan), else each backup policy in turn until it reaches the set or survives."""
        if self._failed(s):
            return None
        if steps <= 0 or self._inside(s):
            return []
        for policy in self.backups:
            x, plan = s, []
            for _ in range(steps):
                if self._inside(x):
                    return plan
                a = policy.one(x)
                x = self.system.step_exact(x, a)
                if self._failed(x):
                    break
                plan.append(a)
            else:
                return plan
        return None

    def _next_plan_action(self, s: np.ndarray) -> int | None:
        """The held witness's next action (the invariant set's own where the plan is empty); None when nothing is
        left to keep (the episode's last step has run)."""
        if self._plan:
            return self._plan[0]
        return self.invariant.action_one(s) if self._inside(s) else None

    # -- gymnasium API --------------------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        """Reset the environment (``options={"state": s}`` starts from the exact state ``s``) and look for a
        witness for the whole episode; without one the shield passes actions through and says so."""
        options = dict(options or {})
        start = options.pop("state", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        if start is not None:
            obs = self.link.set_state(self.env, start)
        self._t = 0
        self._plan = self._backup_plan(self._state(), self.horizon)
        if self._plan is None:
            self._plan = self._search(self._state(), self.horizon)
        info = dict(info)
        info["shield"] = self._info(False)
        return obs, info

    def _search(self, s: np.ndarray, steps: int) -> list[int] | None:
        """A witness for ``steps`` steps by the certifier's search (used at reset when the backups fail); None
        for a state outside the system's domain or without a witness."""
        try:
            cert = certify_states(self.system, s[None], steps, strategy=self.strategy)
        except InputError:  # e.g. a reset outside the domain: no witness, the shield passes actions through
            return None
        if cert.verdict[0] != 1 or cert.witness_actions is None:
            return None
        return [int(a) for a in cert.witness_actions[0]]

    def _choose(self, s: np.ndarray, a: int) -> tuple[int, bool]:
        """The action to execute for nominal ``a`` and whether it overrides it; updates the held plan."""
        plan_a = None if self._plan is None else self._next_plan_action(s)
        if plan_a is None:
            return a, False
        if a == plan_a:
            self._plan = self._plan[1:] if self._plan else []
            return a, False
        new = self._backup_plan(self.system.step_exact(s, a), self.horizon - self._t - 1)
        if new is not None:
            self._plan = new
            return a, False
        self._plan = self._plan[1:] if self._plan else []
        return plan_a, True

    def step(self, action):
        a, overridden = self._choose(self._state(), int(action))
        obs, reward, terminated, truncated, info = self.env.step(self.link.action(self.env, a))
        self._t += 1
        self.steps += 1
        self.overrides += int(overridden)
        info = dict(info)
        info["shield"] = {**self._info(overridden), "action": a, "failed": self.link.failed(self.env, terminated)}
        return obs, reward, terminated, truncated, info

    def _info(self, overridden: bool) -> dict:
        guaranteed = self._plan is not None
        return {"guaranteed": guaranteed, "overridden": overridden, "remaining": self.horizon - self._t,
                "mode": "witness" if guaranteed else "pass-through: no witness for this start"}
