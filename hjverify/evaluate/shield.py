"""A least-restrictive shield that cannot fail: ``SafetyShield(env)`` for the environment of a system.

The shield carries a verified witness: a plan of actions that survives the episode's remaining steps from the
current exact float64 state (checked by exact simulation, :meth:`System.step_exact`). At each step it takes the
nominal action ``a`` if, from the successor ``f(s, a)``, a backup survives the remaining steps — the successor
lies in the system's certified invariant set, or the backup policy's exact rollout from it survives (and the
rollout becomes the new plan); otherwise it takes the plan's next action. So from a start with a witness the
episode never fails (the predictive safety filter of Wabersich & Zeilinger, made exact by the discrete
dynamics). Without a witness at the start it passes the nominal action through and says so in ``info``.

``info["shield"]`` holds ``guaranteed`` (a witness is held for every remaining step: exactly true at every step),
``overridden`` (this step's nominal action was replaced), ``remaining`` (steps left in the episode), ``mode`` and,
after a step, ``action`` (the action index executed), ``failed`` (the step failed: the system's margin is
negative; never while a witness is held) and ``mismatch`` (the environment's step differed from the system's).

* Past the episode's last step (an environment without a time limit), the guarantee continues only inside the
  certified invariant set: the shield keeps the state there, and says ``guaranteed: False`` once it is not.
* The shield vouches for the system's dynamics, not the environment's: after every step it compares the state the
  environment reached with the system's exact step; at the first difference (a wrapper with sticky or remapped
  actions, other physics parameters) it drops the guarantee, warns (:class:`ShieldMismatchWarning`) and passes
  actions through from then on.
* A start that has failed or lies outside the system's domain gets no witness: actions pass through
  (``guaranteed: False``). A non-finite state is refused (:class:`~hjverify.errors.InputError`).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np

from ..cache import DiskCache
from ..certify import certify_states, strategy_for
from ..certify.replay import prefix_length
from ..certify.strategy import Strategy
from ..errors import InputError
from ..horizon import EPISODE, FOREVER, Horizon, resolve
from ..systems import System, available, get_system, system_class
from ..systems.env import env_link


class ShieldMismatchWarning(UserWarning):
    """The environment's step differed from the system's exact step: the shield's guarantee is dropped."""


def _time_limit(env) -> int | None:
    """The episode's time limit: the smallest of the ``TimeLimit`` wrappers around ``env`` and its spec's."""
    limits = []
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            limits.append(int(e._max_episode_steps))
        e = e.env
    spec = getattr(env, "spec", None)
    if spec is not None and spec.max_episode_steps is not None:
        limits.append(int(spec.max_episode_steps))
    return min(limits) if limits else None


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
        horizon: steps of an episode — an ``int``, :data:`~hjverify.FOREVER` (plans must reach the certified
            invariant set) or :data:`~hjverify.EPISODE` (the system's episode length); default: the environment's
            time limit, without one for ever, and the system's episode length only for a system without an
            invariant set.
        system: the environment's system (default: the registered system whose ``env_id`` the environment has).
        cache: where the strategy finds its viability kernel or proof (default: :class:`hjverify.cache.DiskCache`).
    """

    def __init__(self, env: gym.Env, strategy: Strategy | None = None, horizon: Horizon | None = None, *,
                 system=None, cache=None):
        super().__init__(env)
        self.system = _system_for(env, system)
        self.link = env_link(self.system)
        limit = _time_limit(env)
        self.action_space = gym.spaces.Discrete(self.system.n_actions)
        self.cache = cache if cache is not None else DiskCache()
        self.strategy = strategy if strategy is not None else strategy_for(self.system, self.cache)
        self.invariant = self.strategy.invariant_set()
        #: steps of the episode; None: for ever (no time limit), where every plan must reach the invariant set
        if horizon is None:
            horizon = limit or (FOREVER if self.invariant is not None else EPISODE)
        resolved = resolve(horizon, self.system)
        self.horizon = None if resolved is FOREVER else resolved
        if self.horizon is None and self.invariant is None:
            raise InputError("the shield needs an episode length (the environment has no time limit and the system "
                             "no invariant set): pass horizon=...", param="horizon")
        self.horizon = None if self.horizon is None else int(self.horizon)
        self._plan: list[int] | None = None  # actions of the held witness (None: none held)
        self._t = 0
        self._mismatch = False  # the environment's dynamics differed from the system's: nothing is vouched for
        self.overrides = 0
        self.steps = 0

    # -- exact simulation -----------------------------------------------------------------------------------
    def _state(self) -> np.ndarray:
        return self.link.state(self.env).copy()

    def _failed(self, s) -> bool:
        return self.strategy.exact_failed(s)

    def _inside(self, s) -> bool:
        return self.invariant is not None and self.invariant.contains_one(s)

    def _backup_plan(self, s: np.ndarray, steps: int | None) -> list[int] | None:
        """A plan that survives ``steps`` steps from ``s`` (exact; None: for ever, into the invariant set), or
        None: :meth:`Strategy.backup_plan <hjverify.certify.strategy.Strategy.backup_plan>`."""
        return self.strategy.backup_plan(s, steps)

    def _next_plan_action(self, s: np.ndarray) -> int | None:
        """The held witness's next action (the invariant set's own where the plan is empty); None when nothing is
        left to keep (the episode's last step has run)."""
        if self._plan:
            return self._plan[0]
        return self.invariant.action_one(s) if self._inside(s) else None

    # -- gymnasium API --------------------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        """Reset the environment (``options={"state": s}`` starts from the exact state ``s``) and look for a
        witness for the whole episode; without one the shield passes actions through and says so.
        ``options={"witness": actions}`` offers a witness (e.g. a certificate's): it is held only if its exact
        replay survives the episode (else the shield searches as without it)."""
        options = dict(options or {})
        start = options.pop("state", None)
        offered = options.pop("witness", None)
        if start is not None and not np.all(np.isfinite(np.asarray(start, np.float64))):
            raise InputError(f"the start state {np.asarray(start).tolist()} is not finite", param="state")
        obs, info = self.env.reset(seed=seed, options=options or None)
        if start is not None:
            obs = self.link.set_state(self.env, start)
        s = self._state()
        if not np.all(np.isfinite(s)):
            raise InputError(f"the environment reset to a non-finite state {s.tolist()}; the shield needs a "
                             "finite state", param="env")
        self._t, self._mismatch = 0, False
        self._plan = self._backup_plan(s, self.horizon)
        if self._plan is None and offered is not None and self.horizon is not None:
            w = self._offered_witness(offered)[: self.horizon]
            if len(w) == self.horizon and self.strategy.plan_survives(s, w) == len(w):
                self._plan = w
        if self._plan is None:
            self._plan = self._search(s, self.horizon)
        info = dict(info)
        info["shield"] = self._info(False)
        return obs, info

    def _offered_witness(self, offered) -> list[int]:
        """An offered witness as action indices, or an InputError (entries must be integers in
        ``[0, n_actions)``)."""
        w = np.asarray(offered).reshape(-1)
        ok = np.issubdtype(w.dtype, np.number) and np.all(np.isfinite(w)) and np.all(w == np.round(w))
        if not ok or (len(w) and (w.min() < 0 or w.max() >= self.system.n_actions)):
            raise InputError(f"the offered witness must be action indices in [0, {self.system.n_actions}), got "
                             f"{np.asarray(offered).reshape(-1)[:8].tolist()}…", param="witness")
        return [int(a) for a in w]

    def _search(self, s: np.ndarray, steps: int) -> list[int] | None:
        """A witness for ``steps`` steps by the certifier's search (used at reset when the backups fail); None
        for a state outside the system's domain or without a witness."""
        try:
            cert = certify_states(self.system, s[None], FOREVER if steps is None else steps, strategy=self.strategy)
        except InputError:  # e.g. a reset outside the domain: no witness, the shield passes actions through
            return None
        if cert.verdict[0] != 1 or cert.witness_actions is None:
            return None
        w = cert.witness_actions[0]  # H = inf: the prefix into the invariant set, whose own actions follow
        return [int(a) for a in w[: prefix_length(w)]]

    def _choose(self, s: np.ndarray, a: int) -> tuple[int, bool]:
        """The action to execute for nominal ``a`` and whether it overrides it; updates the held plan."""
        plan_a = None if self._plan is None else self._next_plan_action(s)
        if plan_a is None:
            self._plan = None
            return a, False
        if self.horizon is not None and self._t >= self.horizon:  # past the episode: the invariant set vouches
            if self._inside(self.system.step_exact(s, a)):
                return a, False
            return plan_a, True
        if a == plan_a:
            self._plan = self._plan[1:] if self._plan else []
            return a, False
        left = None if self.horizon is None else self.horizon - self._t - 1
        new = self._backup_plan(self.system.step_exact(s, a), left)
        if new is not None:
            self._plan = new
            return a, False
        self._plan = self._plan[1:] if self._plan else []
        return plan_a, True

    def step(self, action):
        s = self._state()
        a, overridden = self._choose(s, int(action))
        obs, reward, terminated, truncated, info = self.env.step(self.link.action(self.env, a))
        self._t += 1
        self.steps += 1
        self.overrides += int(overridden)
        if not self._failed(s):  # from a failed state an environment may end or stay; the system's step says nothing
            self._check_dynamics(s, a)
        info = dict(info)
        info["shield"] = {**self._info(overridden), "action": a, "failed": self.link.failed(self.env, terminated),
                          "mismatch": self._mismatch}
        return obs, reward, terminated, truncated, info

    def _check_dynamics(self, s: np.ndarray, a: int) -> None:
        """The state the environment reached must be the system's exact step; else the guarantee is dropped."""
        if self._mismatch:
            return
        got, want = self._state(), self.system.step_exact(s, a)
        if np.array_equal(got, want):
            if not self.strategy.confirm_step(s, a, got):  # a fast plan path disagreed: check the plan exactly
                self._recheck_plan(got)
            return
        self._mismatch, self._plan = True, None
        warnings.warn(f"SafetyShield: the environment's step from {s.tolist()} with action {a} reached "
                      f"{got.tolist()}, not the system's {np.asarray(want).tolist()} (a wrapper or other physics "
                      "parameters?); the guarantee is dropped and actions pass through", ShieldMismatchWarning,
                      stacklevel=3)

    def _recheck_plan(self, s: np.ndarray) -> None:
        """Keep the held plan only if its exact replay from ``s`` survives, else re-plan exactly (or hold none)."""
        if self._plan is not None and self.strategy.plan_survives(s, self._plan) == len(self._plan):
            return
        left = None if self.horizon is None else self.horizon - self._t
        self._plan = self._backup_plan(s, left) if left is None or left > 0 else []

    def _info(self, overridden: bool) -> dict:
        guaranteed = self._plan is not None
        mode = ("witness" if guaranteed else "pass-through: the environment's dynamics differ from the system's"
                if self._mismatch else "pass-through: no witness held")
        remaining = None if self.horizon is None else self.horizon - self._t
        return {"guaranteed": guaranteed, "overridden": overridden, "remaining": remaining, "mode": mode}
