"""Exact replay of action sequences: how every witness is checked.

:func:`survived` steps many states at once with the system's own float64 ``step`` (the environments' arithmetic:
CartPole's equals Gymnasium's ``CartPoleEnv.step`` bit for bit, the kart's is the function ``Kart-v0`` calls; both
are tested); :func:`survived_in_env` replays one sequence in the Gymnasium environment itself, through its
wrappers and the system's :class:`~hjverify.systems.env.EnvLink`.
"""

from __future__ import annotations

import numpy as np

from ..systems.env import env_link


def step_rows(system, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Successors of ``states`` ``[N, d]``, row ``i`` under action ``actions[i]`` (float64)."""
    out = np.empty_like(states)
    for a in np.unique(actions):
        rows = actions == a
        out[rows] = system.step(states[rows], int(a), xp=np)
    return out


def failed(system, states: np.ndarray) -> np.ndarray:
    """``g < 0``: the states the environment terminates; a state with a coordinate or margin that is not a
    finite number counts too (no witness survives through one: NaN < 0 is false)."""
    with np.errstate(invalid="ignore"):
        return ~(np.asarray(system.margin(states, xp=np)) >= 0) | ~np.isfinite(states).all(axis=-1)


def survived(system, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Per row, the number of steps the action sequence survives from the state (``actions[i, t] < 0`` ends a
    sequence early; a row survives all its steps if no successor fails). ``-1`` where the start has failed."""
    s = np.array(states, dtype=np.float64)
    n, horizon = actions.shape
    out = np.where(failed(system, s), -1, horizon).astype(np.int64)
    alive = out == horizon
    for t in range(horizon):
        act = actions[:, t]
        live = alive & (act >= 0)
        ended = alive & (act < 0)
        out[ended] = t
        alive &= ~ended
        if not live.any():
            break
        idx = np.flatnonzero(live)
        s[idx] = step_rows(system, s[idx], act[idx])
        bad = idx[failed(system, s[idx])]
        out[bad] = t
        alive[bad] = False
    return out


def prefix_length(actions: np.ndarray) -> int:
    """Length of a prefix stored ``−1``-padded: up to its first negative entry."""
    neg = np.flatnonzero(np.asarray(actions) < 0)
    return int(neg[0]) if len(neg) else len(actions)


def prefix_reaches(system, states: np.ndarray, prefixes: np.ndarray, invariant) -> np.ndarray:
    """Per row, whether the prefix (``−1``-padded actions) survives from the state, with no −1 before its end and
    no action outside the action set, and ends in ``invariant`` (an :class:`~hjverify.certify.strategy.
    InvariantSet`): the H = inf witness."""
    states = np.asarray(states, np.float64)
    prefixes = np.asarray(prefixes).reshape(len(states), -1)
    if invariant is None:
        return np.zeros(len(states), bool)
    lengths = np.array([prefix_length(p) for p in prefixes], np.int64)
    cols = np.arange(prefixes.shape[1])
    padded = np.all(np.where(cols[None] >= lengths[:, None], prefixes == -1, True), axis=1)
    ok = padded & np.all(np.where(cols[None] < lengths[:, None], prefixes < system.n_actions, True), axis=1)
    ok[ok] = survived(system, states[ok], prefixes[ok]) == lengths[ok]
    ends = states.copy()
    for t in range(prefixes.shape[1]):
        live = np.flatnonzero(ok & (lengths > t))
        if not len(live):
            break
        ends[live] = step_rows(system, ends[live], prefixes[live, t].astype(np.int64))
    ok[ok] = np.asarray(invariant.contains(ends[ok]), bool)
    return ok


def survived_in_env(system, state, actions, env=None) -> int:
    """Steps the sequence survives when replayed in the system's Gymnasium environment (through its wrappers and
    :class:`~hjverify.systems.env.EnvLink`; a time limit long enough for the sequence), started in the exact
    float64 ``state``. ``env``: an environment of yours to replay in (it is reset, not closed)."""
    link = env_link(system)
    own = env is None
    env = link.make(len(actions) + 1) if own else env
    try:
        env.reset(seed=0)
        link.set_state(env, state)
        for t, a in enumerate(actions):
            if a < 0:
                return t
            _, _, failed, done = link.step(env, int(a))
            if failed:
                return t
            if done:  # the episode ended without a failure: the rest of the sequence cannot be replayed here
                return t + 1
        return len(actions)
    finally:
        if own:
            env.close()
