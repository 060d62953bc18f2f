"""Exact replay of action sequences: how every witness is checked.

:func:`survived` steps many states at once with the system's own float64 ``step`` (the environments' arithmetic:
CartPole's equals Gymnasium's ``CartPoleEnv.step`` bit for bit, the kart's is the function ``Kart-v0`` calls; both
are tested); :func:`survived_in_env` replays one sequence in the Gymnasium environment itself.
"""

from __future__ import annotations

import numpy as np

from ..systems.env import make_env, set_state


def step_rows(system, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Successors of ``states`` ``[N, d]``, row ``i`` under action ``actions[i]`` (float64)."""
    out = np.empty_like(states)
    for a in np.unique(actions):
        rows = actions == a
        out[rows] = system.step(states[rows], int(a), xp=np)
    return out


def failed(system, states: np.ndarray) -> np.ndarray:
    """``g < 0``: the states the environment terminates."""
    return np.asarray(system.margin(states, xp=np)) < 0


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


def survived_in_env(system, state, actions) -> int:
    """Steps the sequence survives when replayed in the system's Gymnasium environment (unwrapped: no time
    limit), started in the exact float64 ``state``."""
    env, _ = make_env(system)
    try:
        env.reset(seed=0)
        set_state(env, state)
        u = env.unwrapped
        for t, a in enumerate(actions):
            if a < 0:
                return t
            _, _, terminated, _, _ = u.step(int(a))
            if terminated:
                return t
        return len(actions)
    finally:
        env.close()
