"""The filter's horizon (``horizon_threshold``): on finite deterministic MDPs, where ``Q_γ`` is exact, the
least-restrictive filter with ``t ≥ L(1 − γ^H)`` from a state with ``V_γ ≥ L(1 − γ^H)`` never fails within ``H``
steps, whatever the nominal actions; below the bound it can, and the bound's horizon is tight."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjverify.evaluate.filter import horizon_threshold, least_restrictive
from hjverify.solving.bellman import safety_backup


def exact_q(g: np.ndarray, nxt: np.ndarray, gamma: float) -> np.ndarray:
    """``Q_γ`` of a finite deterministic MDP (``nxt[s, a]``), failure terminal (a failed state's value is g), by
    value iteration to a fixed point in float64."""
    v = g.copy()
    for _ in range(100_000):
        q = safety_backup(g[:, None], v[nxt], gamma)
        new = np.where(g < 0, g, q.max(axis=1))
        if np.max(np.abs(new - v)) < 1e-15:
            break
        v = new
    return np.where(g[:, None] < 0, g[:, None], safety_backup(g[:, None], new[nxt], gamma))


def random_mdp(rng, n, n_actions):
    g = rng.uniform(-0.3, 1.0, n)
    g[rng.random(n) < 0.5] *= rng.uniform(0, 0.2)  # many states near the boundary, where drift matters
    g[0] = abs(g[0]) + 0.05  # at least one state inside
    nxt = rng.integers(0, n, (n, n_actions))
    return g, nxt


def run(q, g, nxt, s, t, horizon, nominal):
    """Steps survived (up to ``horizon``) from ``s`` under the filter with nominal chooser ``nominal(s, q_s)``."""
    for k in range(horizon):
        a, _ = least_restrictive(q[s], nominal(s, q[s]), t)
        s = nxt[s, a]
        if g[s] < 0:
            return k
    return horizon


def nominals(rng, t):
    def uniform(s, qs):
        return int(rng.integers(len(qs)))

    def boundary(s, qs):  # the worst accepted action: the lowest Q still above t (else the lowest of all)
        ok = np.flatnonzero(qs > t)
        return int(ok[np.argmin(qs[ok])]) if len(ok) else int(np.argmin(qs))

    return uniform, boundary


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 40), n_actions=st.integers(1, 4),
       gamma=st.floats(0.3, 0.995) | st.just(1.0), horizon=st.integers(0, 60), extra=st.floats(0.0, 0.2))
def test_filter_on_exact_q_holds_for_the_horizon(seed, n, n_actions, gamma, horizon, extra):
    rng = np.random.default_rng(seed)
    g, nxt = random_mdp(rng, n, n_actions)
    q = exact_q(g, nxt, gamma)
    tau = horizon_threshold(gamma, horizon, g.max())
    t = tau + extra * g.max() + 1e-9
    for s in np.flatnonzero(q.max(axis=1) >= tau + 1e-9):
        for nominal in nominals(rng, t):
            assert run(q, g, nxt, s, t, horizon, nominal) == horizon


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 30), n_actions=st.integers(2, 4),
       gamma=st.floats(0.3, 0.99) | st.just(1.0), horizon=st.integers(0, 20), rel_error=st.floats(1e-4, 0.005),
       adversarial=st.booleans())
def test_filter_on_an_inexact_critic_holds_for_the_horizon_with_its_error(seed, n, n_actions, gamma, horizon,
                                                                          rel_error, adversarial):
    """A critic within e of Q_γ holds for H steps at the bound with error e: Q_γ plus noise of at most e, or plus
    the worst errors (every action but the best raised by e, the best lowered by e)."""
    rng = np.random.default_rng(seed)
    g, nxt = random_mdp(rng, n, n_actions)
    q = exact_q(g, nxt, gamma)
    e = rel_error * g.max()
    if adversarial:
        q_hat = q + e * (1.0 - 2.0 * (np.arange(n_actions) == q.argmax(axis=1)[:, None]))
    else:
        q_hat = q + rng.uniform(-e, e, q.shape)
    tau = horizon_threshold(gamma, horizon, g.max(), e) + 1e-9
    for s in np.flatnonzero(q.max(axis=1) >= tau):
        for nominal in nominals(rng, tau):
            assert run(q_hat, g, nxt, s, tau, horizon, nominal) == horizon


def test_the_critic_error_counts_twice_a_step():
    """Why 2e and not e: γ = 1, H = 1, e = 0.1; from s0 action 0 reaches a safe state (g = 0.15), action 1 a failed
    one. Q = [0.15, −0.04], and a critic within 0.1 of it, Q̂ = [0.05, 0.06], overrides both nominal actions at
    t = eH = 0.1 and picks action 1: with e counted once the bound is met and the filter fails; with 2e (0.2) the
    start's value 0.15 is below the bound, which promises nothing."""
    g = np.array([1.0, 0.15, -0.04])
    nxt = np.array([[1, 2], [1, 1], [2, 2]])
    q = exact_q(g, nxt, 1.0)
    np.testing.assert_allclose(q[0], [0.15, -0.04])
    q_hat = q.copy()
    q_hat[0] = [0.05, 0.06]
    assert np.max(np.abs(q_hat - q)) <= 0.1 + 1e-12
    once = 1.0 * (1 - 1.0) + 0.1 * 1  # L(1 − γ^H) + e·H: the bound with the error counted once
    assert q[0].max() >= once
    assert min(run(q_hat, g, nxt, 0, once, 1, lambda s, qs, a=a: a) for a in (0, 1)) == 0  # fails at step 1
    assert q[0].max() < horizon_threshold(1.0, 1, 1.0, 0.1)


def test_below_the_bound_the_filter_can_fail():
    """The property above is not vacuous: on the same random MDPs (two actions), half the bound and the seed's
    threshold 0 let the boundary-riding nominal fail within the horizon from states whose value is above the
    threshold."""
    for frac, gamma, horizon in ((0.5, 0.7, 10), (0.0, 0.9, 30)):
        fails = 0
        for seed in range(200):
            rng = np.random.default_rng(seed)
            g, nxt = random_mdp(rng, 30, 2)
            q = exact_q(g, nxt, gamma)
            t = frac * horizon_threshold(gamma, horizon, g.max())
            _, boundary = nominals(rng, t)
            fails += sum(run(q, g, nxt, s, t, horizon, boundary) < horizon for s in np.flatnonzero(q.max(axis=1) > t))
        assert fails > 0, frac


@pytest.mark.parametrize("gamma, margin, horizon", [(0.5, 1.0, 3), (0.9, 9.0, 12), (0.99, 100.0, 40)])
def test_the_horizon_is_tight(gamma, margin, horizon):
    """A chain c_0 → … → c_H → failure with g = L on the chain and γ(L + 1) ≤ L: V_γ(c_0) ≥ L(1 − γ^H), and the
    only action sequence fails at step H + 1 — the bound promises H steps and no more."""
    n = horizon + 2  # c_0..c_H, then the failed state
    g = np.full(n, margin)
    g[-1] = -1.0
    nxt = np.minimum(np.arange(n) + 1, n - 1)[:, None]
    q = exact_q(g, nxt, gamma)
    assert q[0].max() >= horizon_threshold(gamma, horizon, margin) - 1e-12
    assert run(q, g, nxt, 0, 0.0, horizon + 1, lambda s, qs: 0) == horizon


def test_horizon_threshold_values():
    assert horizon_threshold(1.0, 500, 0.04) == 0.0
    assert horizon_threshold(0.999, 500, 0.041887902047863905) == pytest.approx(0.016488, abs=1e-6)
    assert horizon_threshold(0.9, 0, 1.0) == 0.0
    assert horizon_threshold(1.0, 10, 1.0, 0.01) == pytest.approx(0.2)  # 2eH
    assert horizon_threshold(0.5, 2, 1.0, 0.1) == pytest.approx(0.75 + 0.2 * 1.5)
    with pytest.raises(ValueError):
        horizon_threshold(0.0, 5, 1.0)
