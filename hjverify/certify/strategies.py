"""How each system is certified: an ordered list of stages, cheap ones first.

Every stage records into the :class:`~hjverify.certify.core.Ledger` (which replays witnesses before they count).
The generic strategy (the kart, the double integrator, any new system) uses the system's inner cell kernel as its
certified invariant set, the outer cell kernel and the interval enumeration as refutations, and a grid value as the
search heuristic; CartPole has its own (:mod:`hjverify.certify.cartpole`).
"""

from __future__ import annotations

import numpy as np

from .search import beam_search, refute_by_enumeration, rollout


class KernelInvariant:
    """The invariant fixed point of an inner cell kernel, as a certified invariant set with its policy."""

    def __init__(self, kernel):
        from ..viability import FOREVER

        self.kernel = kernel
        self._forever = kernel.inner_level.reshape(-1) == FOREVER
        self._action = kernel.inner_action.reshape(-1)

    def contains(self, states: np.ndarray) -> np.ndarray:
        cand = self.kernel.cells.containing(states)
        return np.any((cand >= 0) & self._forever[np.maximum(cand, 0)], axis=1)

    def action(self, states: np.ndarray) -> np.ndarray:
        cand = self.kernel.cells.containing(states)
        ok = (cand >= 0) & self._forever[np.maximum(cand, 0)]
        first = np.argmax(ok, axis=1)
        return self._action[cand[np.arange(len(cand)), first]].astype(np.int64)

    def contains_one(self, state: np.ndarray) -> bool:
        return bool(self.contains(np.asarray(state)[None])[0])

    def action_one(self, state: np.ndarray) -> int:
        return int(self.action(np.asarray(state)[None])[0])

    def describe(self) -> dict:
        k = self.kernel
        return {"kind": "inner cell kernel (fixed point)", "cells": list(k.cells.shape),
                "invariant_fraction": k.invariant_fraction, "path": k.info.get("source"),
                "sha256": k.info.get("sha256")}


class Policy:
    """A named batched policy ``[B, d] -> [B]`` with a single-state form ``one(state) -> int``."""

    def __init__(self, fn, name: str):
        self.fn, self.__name__ = fn, name

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self.fn(states)

    def one(self, state: np.ndarray) -> int:
        return int(self.fn(np.asarray(state)[None])[0])


class Strategy:
    """Base: subclasses return their stages (callables taking the ledger) and describe themselves."""

    name = "?"

    def __init__(self, system):
        self.system = system

    def stages(self, ledger) -> list:
        raise NotImplementedError

    def invariant_set(self):
        """The system's certified invariant set (``contains``, ``action``, ``describe``), or None."""
        return None

    def backup_policies(self) -> list:
        """Batched policies tried, in order, to find a plan into the invariant set (witness finders, shield)."""
        return []

    def describe(self) -> dict:
        return {"name": self.name}

    # -- shared stages ----------------------------------------------------------------------------------------
    def invariant_stage(self, invariant, name: str):
        """States in a certified invariant set: safe forever; for a finite horizon, with the set's policy as the
        witness (replayed)."""

        def invariant_set(ledger):
            idx = ledger.open()
            inside = idx[invariant.contains(ledger.states[idx])]
            if ledger.horizon is None:
                ledger.safe_forever(inside, name)
                return
            actions, _, _ = rollout(self.system, ledger.states[inside], invariant.action, ledger.horizon)
            ledger.witnessed(inside, actions, name)

        return invariant_set

    def policy_stage(self, policy, name: str, invariant=None):
        """A batched policy as a witness finder (for H = inf: only paths that reach the invariant set count)."""

        def policy_rollout(ledger):
            idx = ledger.open()
            horizon = ledger.horizon or self.prefix_steps
            actions, surv, entered = rollout(self.system, ledger.states[idx], policy, horizon, invariant)
            if ledger.horizon is None:
                ledger.safe_forever(idx[entered >= 0], name + " to the invariant set")
            else:
                ok = surv == horizon
                ledger.witnessed(idx[ok], actions[ok], name)

        return policy_rollout

    def beam_stage(self, width: int, score, invariant=None):
        def beam(ledger):
            idx = ledger.open()
            horizon = ledger.horizon or self.prefix_steps
            for chunk in np.array_split(idx, max(1, len(idx) // 64)):
                if not len(chunk):
                    continue
                actions, reached = beam_search(self.system, ledger.states[chunk], horizon, width, score, invariant)
                if ledger.horizon is None:
                    into = (reached >= 0) & (reached < horizon)
                    ledger.safe_forever(chunk[into], f"beam search (width {width}) to the invariant set")
                else:
                    found = reached >= 0
                    ledger.witnessed(chunk[found], actions[found], f"beam search (width {width})")

        beam.__name__ = f"beam_{width}"
        return beam

    def enumeration_stage(self, budget: int):
        def enumeration(ledger):
            idx = ledger.open()
            horizon = ledger.horizon or self.prefix_steps
            steps = refute_by_enumeration(self.system, ledger.states[idx], horizon, budget)
            ledger.refuted(idx[steps >= 0], steps[steps >= 0], f"interval enumeration (budget {budget})")

        return enumeration

    #: steps searched for a prefix into the invariant set, or for a refutation, when the horizon is infinite
    prefix_steps = 1000


class GenericStrategy(Strategy):
    """Inner/outer cell kernels (``System.kernel_cells``), a grid-value heuristic, beam search, enumeration."""

    name = "generic"

    def __init__(self, system):
        super().__init__(system)
        self._kernel = None
        self._value = None

    def invariant_set(self):
        kernel = self.kernel()
        return KernelInvariant(kernel) if kernel is not None and kernel.inner_converged else None

    def backup_policies(self):
        return [Policy(self.greedy, "greedy on the grid value")]

    def kernel(self):
        if self._kernel is None and self.system.kernel_cells is not None:
            from ..artifacts import kernel_cached
            from ..viability import Cells

            self._kernel = kernel_cached(self.system, Cells.for_system(self.system, self.system.kernel_cells))
        return self._kernel

    def value(self):
        """The undiscounted grid value on the default grid (cached): the search heuristic."""
        if self._value is None:
            from ..artifacts import solve_cached
            from ..grid import Grid
            from ..solver import SolverSettings

            settings = SolverSettings(gamma=1.0, horizon=self.system.undiscounted_horizon)
            self._value = solve_cached(self.system, Grid.for_system(self.system), settings)
        return self._value

    def score(self, states: np.ndarray) -> np.ndarray:
        v = self.value().value_at(states)
        return np.where(np.isnan(v), np.inf, -v)

    def greedy(self, states: np.ndarray) -> np.ndarray:
        """The action whose successor has the largest interpolated grid value."""
        succ = np.stack([self.system.step(states, a, xp=np) for a in range(self.system.n_actions)])
        return np.argmin(np.stack([self.score(s) for s in succ]), axis=0)

    def stages(self, ledger):
        st = []
        kernel = self.kernel()
        invariant = self.invariant_set()
        if invariant is not None:
            ledger.info["invariant_set"] = invariant.describe()
            st.append(self.invariant_stage(invariant, "inner cell kernel"))
        if kernel is not None:

            def outer_kernel(ledger):
                idx = ledger.open()
                steps = kernel.refuted_within(ledger.states[idx])
                ok = steps >= 0
                ledger.refuted(idx[ok], steps[ok], "outer cell kernel")

            st.append(outer_kernel)
        for policy in self.backup_policies():
            st.append(self.policy_stage(policy, policy.__name__, invariant))
        for width in ledger.settings.beam:
            st.append(self.beam_stage(width, self.score, invariant))
        st.append(self.enumeration_stage(ledger.settings.frontier))
        return st

    def describe(self):
        k = self._kernel
        return {"name": self.name, "kernel_cells": None if k is None else list(k.cells.shape),
                "heuristic": "undiscounted grid value on the default grid"}


def _cartpole(system):
    from .cartpole import CartPoleStrategy

    return CartPoleStrategy(system)


#: strategies by the name a system gives in ``System.certifier``
STRATEGIES = {"generic": GenericStrategy, "cartpole": _cartpole}


def strategy_for(system) -> Strategy:
    return STRATEGIES[system.certifier](system)
