"""Where a training episode starts: the environment's reset distribution, or — in *exploring episodes* added
between the training episodes — inside the constraint set, so that the safety critic sees the states it is
judged on.

The safety critic is audited on states drawn uniformly from the system's sample box inside the constraints; an
agent that only ever starts from the reset distribution (CartPole: every coordinate within ±0.05) and stays near
it teaches its critic nothing about most of that set, and the critic then calls it unsafe (false-unsafe ≈ 100 %
for the annealed recipe). Two kinds of exploring start (:attr:`TrainConfig.explore_from`):

* ``"box"`` — uniform in :meth:`System.sample_box` where the margin is ≥ 0 (the audit's own distribution);
* ``"counterexamples"`` — the monitor sample's states on which the critic was wrong at the last monitor point
  (certified unsafe but called safe, or certified safe but called unsafe; undecided states are never used), at the
  threshold in force after that point (with the adaptive threshold, the one just chosen to call at most
  ``threshold_epsilon`` of the certified-unsafe monitor states safe — so the pool is then mostly certified-safe
  states the critic calls unsafe), and the box while there are none yet. The monitor's curves of such a run are then measured on states it trained
  from; the threshold and the evaluation use their own held-out samples.

``TrainConfig.episodes`` counts the training episodes (from reset) only: with ``explore_starts = r``, training
episode ``e`` is followed by ``⌊(e + 1)·r⌋ − ⌊e·r⌋`` exploring episodes (``r`` of them per training episode on
average), a fixed schedule (:meth:`Starts.plan`), so every seed has the same training episodes and their returns
line up over seeds, and a configuration with exploring starts is compared with one without at the same number of
training episodes. The safety discount's schedule and the monitor count training episodes; exploring episodes
learn like the others (the replay, every update). Each episode's log record says how it started (``"start"``:
``"reset"``, ``"box"`` or ``"counterexample"``) and which training episode it belongs to (``"episode"``).
"""

from __future__ import annotations

import math

import numpy as np

from ..certify import SAFE, UNSAFE

#: offset of the exploring starts' random stream from the run's seed (independent of the agent's own)
START_STREAM = 7_777


def from_reset(log: list[dict]) -> list[dict]:
    """The training episodes of a log (those that started from the reset distribution; a log written before
    exploring episodes existed has no ``"start"``: all of its episodes)."""
    return [r for r in log if r.get("start", "reset") == "reset"]


def _floor(x: float) -> int:
    """``⌊x⌋`` of a product like ``n·r`` that should be an integer but rounded just below it (``100 × 0.29``)."""
    return math.floor(x + 1e-9)


class Starts:
    """One run's episode starts (the numpy and the compiled trainer share it)."""

    def __init__(self, system, link, cfg):
        self.system, self.link, self.cfg = system, link, cfg
        self.rng = np.random.default_rng([START_STREAM, int(cfg.seed)])
        self.pool = np.zeros((0, system.state_dim))  #: the last monitor point's counterexamples

    def plan(self) -> list[tuple[int, bool]]:
        """``(training episode, exploring)`` of every episode of the run, in order."""
        r, out = float(self.cfg.explore_starts), []
        for e in range(self.cfg.episodes):
            out.append((e, False))
            out += [(e, True)] * (_floor((e + 1) * r) - _floor(e * r))
        return out

    def begin(self, env, exploring: bool, obs):
        """After ``env.reset``: move the environment to an exploring start if ``exploring``; returns
        ``(observation, kind)``."""
        if not exploring:
            return obs, "reset"
        if self.cfg.explore_from == "counterexamples" and len(self.pool):
            state, kind = self.pool[self.rng.integers(len(self.pool))], "counterexample"
        else:
            state, kind = self._box_state(), "box"
        return self.link.set_state(env, state), kind

    def _box_state(self) -> np.ndarray:
        low, high = self.system.sample_box()
        for _ in range(1000):
            cand = self.rng.uniform(low, high, size=(64, self.system.state_dim))
            inside = cand[np.asarray(self.system.margin(cand)) >= 0]
            if len(inside):
                return inside[0]
        raise RuntimeError(f"no state of {self.system.name}'s sample box has margin >= 0 in 64,000 draws")

    def learn(self, q_max: np.ndarray, cert, threshold: float) -> None:
        """At a monitor point: the states of the monitor sample ``cert`` the critic (``q_max = max_a Q̂``) gets
        wrong at ``threshold`` become the counterexample pool."""
        if self.cfg.explore_from != "counterexamples":
            return
        called_safe = np.asarray(q_max) > threshold
        wrong = ((cert.verdict == UNSAFE) & called_safe) | ((cert.verdict == SAFE) & ~called_safe)
        self.pool = np.asarray(cert.states)[wrong]
