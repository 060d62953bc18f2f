"""How a system is certified: a :class:`Strategy` is an ordered list of stages, cheap ones first.

Every stage records into the :class:`~hjverify.certify.core.Ledger` (which replays witnesses before they count).
:class:`GenericStrategy` (the kart, the double integrator, any new system) uses the system's inner viability kernel
as its certified invariant set, the outer viability kernel and the interval enumeration as refutations, and a grid
value as the search heuristic; a system with a strategy of its own names it in ``System.certifier``
(``"module:Class"``, e.g. CartPole's :mod:`hjverify.certify.cartpole`). A strategy gets what it needs computed from
the :class:`~hjverify.certify.resources.Resources` passed to it.

The extension points, declared here: :class:`Strategy` (subclass it), :class:`InvariantSet` (what an invariant set
offers the certifier and the shield) and :class:`BackupPolicy` (a batched policy with a one-state form).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import numpy as np

from ..entrypoints import load
from ..errors import InputError
from ..horizon import FOREVER, steps
from ..solving import SolverSettings
from ..solving.grid import Grid
from .resources import DEFAULT_RESOURCES, Resources
from .search import beam_search, refute_by_enumeration, rollout
from .threads import threaded
from .viability import INVARIANT, Cells


@runtime_checkable
class InvariantSet(Protocol):
    """A set proven control-invariant and safe, with the policy that keeps it: what a strategy offers for
    ``H = FOREVER`` and what the shield falls back on. Membership must be sound: a state for which ``contains``
    is true must have ``action`` keep its successor in the set, in the environment's float64 arithmetic."""

    def contains(self, states: np.ndarray) -> np.ndarray:
        """``[N] bool``: the states ``[N, d]`` lie in the set."""

    def action(self, states: np.ndarray) -> np.ndarray:
        """``[N] int``: the action that keeps each state (of the set) in it."""

    def contains_one(self, state: np.ndarray) -> bool:
        """:meth:`contains` for one state ``[d]``."""

    def action_one(self, state: np.ndarray) -> int:
        """:meth:`action` for one state ``[d]``, with the environment's exact step."""

    def describe(self) -> dict:
        """JSON-ready: what the set is and the proof behind it (stored in certificates)."""


@runtime_checkable
class BackupPolicy(Protocol):
    """A batched policy ``[B, d] -> [B]`` actions with a one-state form and a name (witness finders, shield)."""

    __name__: str

    def __call__(self, states: np.ndarray) -> np.ndarray: ...

    def one(self, state: np.ndarray) -> int: ...


class KernelInvariant:
    """The invariant fixed point of an inner viability kernel, as a certified invariant set with its policy."""

    def __init__(self, viability_kernel):
        self.viability_kernel = kernel = viability_kernel
        self._forever = kernel.inner_level.reshape(-1) == INVARIANT
        self._action = kernel.inner_action.reshape(-1)

    def contains(self, states: np.ndarray) -> np.ndarray:
        cand = self.viability_kernel.cells.containing(states)
        return np.any((cand >= 0) & self._forever[np.maximum(cand, 0)], axis=1)

    def action(self, states: np.ndarray) -> np.ndarray:
        cand = self.viability_kernel.cells.containing(states)
        ok = (cand >= 0) & self._forever[np.maximum(cand, 0)]
        first = np.argmax(ok, axis=1)
        return self._action[cand[np.arange(len(cand)), first]].astype(np.int64)

    def contains_one(self, state: np.ndarray) -> bool:
        return bool(self.contains(np.asarray(state)[None])[0])

    def action_one(self, state: np.ndarray) -> int:
        return int(self.action(np.asarray(state)[None])[0])

    def describe(self) -> dict:
        k = self.viability_kernel
        return {"kind": "inner viability kernel (fixed point)", "cells": list(k.cells.shape),
                "invariant_fraction": k.invariant_fraction, "path": k.info.get("source"),
                "sha256": k.info.get("sha256")}


class Strategy(ABC):
    """A certification strategy: :meth:`stages` (callables that take the ledger, cheap ones first) and what the
    shield reuses (:meth:`invariant_set`, :meth:`backup_policies`). The shared stages below build on
    :mod:`.search`; a subclass combines them with its own."""

    name = "?"
    #: steps searched for a prefix into the invariant set, or for a refutation, when the horizon is FOREVER
    prefix_steps = 1000

    def __init__(self, system, resources: Resources | None = None):
        self.system = system
        self.resources = resources if resources is not None else DEFAULT_RESOURCES

    @abstractmethod
    def stages(self, ledger) -> list:
        """The stages to run on ``ledger``'s open states, in order."""

    def invariant_set(self) -> InvariantSet | None:
        """The system's certified invariant set, or None."""
        return None

    def backup_policies(self) -> list[BackupPolicy]:
        """Batched policies tried, in order, to find a plan into the invariant set (witness finders, shield)."""
        return []

    def describe(self) -> dict:
        return {"name": self.name}

    def rollout(self, states: np.ndarray, policy: BackupPolicy, horizon: int, invariant=None):
        """:func:`.search.rollout` of ``policy`` from ``states`` (a subclass may compute it faster; every
        witness it yields is replayed before it counts)."""
        return rollout(self.system, states, policy, horizon, invariant)

    # -- plans in the environment's exact arithmetic (the shield's) ------------------------------------------
    def exact_failed(self, state: np.ndarray) -> bool:
        """The state ``[d]`` has failed (not finite, or ``g < 0``)."""
        return not np.all(np.isfinite(state)) or not bool(self.system.margin(state) >= 0)

    def backup_plan(self, state: np.ndarray, steps: int | None) -> list[int] | None:
        """A plan that survives ``steps`` steps from ``state`` with the exact step (:meth:`System.step_exact`),
        or None: empty once the state is in the invariant set (its own policy keeps it), else the first backup
        policy (in order) whose exact rollout reaches the set or survives. ``steps`` None: for ever, so only a
        plan into the invariant set counts (within :attr:`prefix_steps`). What the shield asks at every step; a
        subclass may compute it faster but must return the same plan."""
        invariant = self.invariant_set()

        def inside(x):
            return invariant is not None and invariant.contains_one(x)

        if self.exact_failed(state):
            return None
        if inside(state) or (steps is not None and steps <= 0):
            return []
        forever = steps is None
        for policy in self.backup_policies():
            x, plan = state, []
            for _ in range(self.prefix_steps if forever else steps):
                if inside(x):
                    return plan
                a = policy.one(x)
                x = self.system.step_exact(x, a)
                if self.exact_failed(x):
                    break
                plan.append(a)
            else:
                if not forever or inside(x):
                    return plan
        return None

    def confirm_step(self, state: np.ndarray, action: int, reached: np.ndarray) -> bool:
        """Called by the shield after each executed step with the exact state ``reached``: a strategy whose plans
        are computed on a faster path checks that path here and, at a difference, switches it off and returns
        False (the shield then re-plans). The generic plans are exact: True."""
        return True

    def plan_survives(self, state: np.ndarray, actions) -> int:
        """Steps the plan ``actions`` survives from ``state`` with the exact step (``len(actions)``: all of them;
        −1: the state has failed)."""
        if self.exact_failed(state):
            return -1
        x = np.asarray(state, np.float64)
        for t, a in enumerate(actions):
            x = self.system.step_exact(x, int(a))
            if self.exact_failed(x):
                return t
        return len(actions)

    # -- shared stages ----------------------------------------------------------------------------------------
    def invariant_stage(self, invariant: InvariantSet, name: str):
        """States in a certified invariant set: safe forever; for a finite horizon, with the set's policy as the
        witness (replayed)."""

        def invariant_set(ledger):
            idx = ledger.open()
            inside = idx[invariant.contains(ledger.states[idx])]
            if ledger.horizon is FOREVER:
                ledger.safe_forever(inside, np.zeros((len(inside), 0), np.int16), invariant, name)
                return
            actions, _, _ = rollout(self.system, ledger.states[inside], invariant.action, ledger.horizon)
            ledger.witnessed(inside, actions, name)

        return invariant_set

    def policy_stage(self, policy: BackupPolicy, name: str, invariant: InvariantSet | None = None):
        """A batched policy as a witness finder (for H = FOREVER: only paths that reach the invariant set count)."""

        def policy_rollout(ledger):
            idx = ledger.open()
            horizon = steps(ledger.horizon, self.prefix_steps)
            actions, surv, entered = self.rollout(ledger.states[idx], policy, horizon, invariant)
            if ledger.horizon is FOREVER:
                into = entered >= 0
                ledger.safe_forever(idx[into], prefixes(actions[into], entered[into]), invariant,
                                    name + " to the invariant set")
            else:
                ok = surv == horizon
                ledger.witnessed(idx[ok], actions[ok], name)

        return policy_rollout

    def beam_stage(self, width: int, score, invariant: InvariantSet | None = None):
        """Beam search of width ``width`` ranked by ``score`` (lower is better), 64 states at a time."""

        def beam(ledger):
            idx = ledger.open()
            horizon = steps(ledger.horizon, self.prefix_steps)
            def search(chunk):
                return beam_search(self.system, ledger.states[chunk], horizon, width, score, invariant,
                                   deadline=ledger.deadline)

            chunks = [c for c in np.array_split(idx, max(1, len(idx) // 64)) if len(c)]
            # the starts' beams are independent: chunks on every core (numpy releases the GIL on whole arrays)
            for chunk, (actions, reached) in zip(*threaded(search, chunks, ledger.expired)):
                if ledger.horizon is FOREVER:
                    into = (reached >= 0) & (reached < horizon)
                    ledger.safe_forever(chunk[into], prefixes(actions[into], reached[into]), invariant,
                                        f"beam search (width {width}) to the invariant set")
                else:
                    found = reached >= 0
                    ledger.witnessed(chunk[found], actions[found], f"beam search (width {width})")

        beam.__name__ = f"beam_{width}"
        return beam

    def enumeration_stage(self, budget: int):
        """The sound interval enumeration of every action sequence (:func:`.search.refute_by_enumeration`)."""

        def enumeration(ledger):
            idx = ledger.open()
            horizon = steps(ledger.horizon, self.prefix_steps)
            def step(t, settled):
                ledger.tell(f"enumeration, step {t} of {horizon}", settled)

            k = refute_by_enumeration(self.system, ledger.states[idx], horizon, budget, deadline=ledger.deadline,
                                      on_step=step)
            ledger.refuted(idx[k >= 0], k[k >= 0], f"interval enumeration (budget {budget})")

        return enumeration


def prefixes(actions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The first ``lengths[i]`` actions of each row, −1 after: H = inf witnesses (prefixes into the set)."""
    cols = np.arange(actions.shape[1])
    return np.where(cols[None] < np.asarray(lengths)[:, None], actions, -1).astype(np.int16)


class Policy:
    """A named batched policy ``[B, d] -> [B]`` with a single-state form ``one(state) -> int`` (a
    :class:`BackupPolicy`)."""

    def __init__(self, fn, name: str):
        self.fn, self.__name__ = fn, name

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.fn(states)

    def one(self, state: np.ndarray) -> int:
        return int(self.fn(np.asarray(state)[None])[0])


class GenericStrategy(Strategy):
    """Inner/outer viability kernels (``System.viability_cells``), a grid-value heuristic, beam search and the
    interval enumeration."""

    name = "generic"

    def __init__(self, system, resources: Resources | None = None):
        super().__init__(system, resources)
        self._kernel = None
        self._value = None

    def invariant_set(self):
        """The inner viability kernel's fixed point, if it has one and it is not empty."""
        kernel = self.viability_kernel()
        ok = kernel is not None and kernel.inner_converged and kernel.invariant_fraction > 0
        return KernelInvariant(kernel) if ok else None

    def backup_policies(self):
        return [Policy(self.greedy, "greedy on the grid value")]

    def viability_kernel(self):
        """The system's viability kernel on its ``viability_cells`` (None if it declares none)."""
        if self._kernel is None and self.system.viability_cells is not None:
            cells = Cells.for_system(self.system, self.system.viability_cells)
            self._kernel = self.resources.viability_kernel(self.system, cells)
        return self._kernel

    def value(self):
        """The undiscounted grid value on the default grid: the search heuristic."""
        if self._value is None:
            settings = SolverSettings(gamma=1.0, horizon=self.system.undiscounted_horizon)
            self._value = self.resources.solution(self.system, Grid.for_system(self.system), settings)
        return self._value

    def score(self, states: np.ndarray) -> np.ndarray:
        v = self.value().value_at(states)
        return np.where(np.isnan(v), np.inf, -v)

    def greedy(self, states: np.ndarray) -> np.ndarray:
        """The action whose successor has the largest interpolated grid value."""
        succ = np.stack([self.system.step(states, a, xp=np) for a in range(self.system.n_actions)])
        return np.argmin(self.score(succ), axis=0)  # one interpolation of every successor (point by point)

    def outer_stage(self, kernel):
        """States in cells the outer viability kernel removed: every action sequence fails."""

        def outer_viability_kernel(ledger):
            idx = ledger.open()
            k = kernel.refuted_within(ledger.states[idx])
            ok = k >= 0
            ledger.refuted(idx[ok], k[ok], "outer viability kernel")

        return outer_viability_kernel

    def stages(self, ledger):
        st = []
        kernel = self.viability_kernel()
        invariant = self.invariant_set()
        if invariant is not None:
            ledger.info["invariant_set"] = invariant.describe()
            st.append(self.invariant_stage(invariant, "inner viability kernel"))
        if kernel is not None:
            st.append(self.outer_stage(kernel))
        if invariant is not None or ledger.horizon is not FOREVER:  # else nothing can be proven safe for ever
            self.value()  # the heuristic, computed now: part of the set-up, not of the time limit
            for policy in self.backup_policies():
                st.append(self.policy_stage(policy, policy.__name__, invariant))
            for width in ledger.settings.beam_widths(self.system, steps(ledger.horizon, self.prefix_steps)):
                st.append(self.beam_stage(width, self.score, invariant))
        else:
            ledger.info["invariant_set"] = None  # honest: for H = FOREVER the states not refuted stay undecided
        st.append(self.enumeration_stage(ledger.settings.frontier))
        return st

    def describe(self):
        k = self._kernel
        return {"name": self.name, "viability_cells": None if k is None else list(k.cells.shape),
                "heuristic": "undiscounted grid value on the default grid"}


def strategy_for(system, resources: Resources | None = None) -> Strategy:
    """The strategy ``system`` names (``System.certifier``, a ``"module:Class"``), or the generic one."""
    if system.certifier is None:
        return GenericStrategy(system, resources)
    cls = load(system.certifier, f"certifier of {system.name}", param="system")
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise InputError(f"the certifier of {system.name} ({system.certifier}) is not a Strategy subclass",
                         param="system")
    return cls(system, resources)


__all__ = ["BackupPolicy", "GenericStrategy", "InvariantSet", "KernelInvariant", "Policy", "Strategy",
           "strategy_for"]
