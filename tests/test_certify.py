"""Certified truth: every verdict re-checked by a second, independent route.

Witnesses are replayed in the Gymnasium environments; refutations are checked against independent searches (exact
enumeration of point states, beam searches with other heuristics) that must never outlive the proof step; the
enclosures are checked against sampled float steps; the double integrator against its exact kernel.
"""

import math

import gymnasium as gym
import numpy as np
import pytest

import hjverify  # noqa: F401  (registers hjverify/Kart-v0)
from hjverify import FOREVER, InputError, get_system
from hjverify.certify import SAFE, UNDECIDED, UNSAFE, certify_states, sample_states
from hjverify.certify.intervals import box_image, box_margin
from hjverify.certify.replay import failed, step_rows, survived, survived_in_env

THETA_MAX = 12 * 2 * math.pi / 360


def benchmark_states(n, seed=0):
    return np.random.default_rng(seed).uniform([-2.4, -3, -THETA_MAX, -3], [2.4, 3, THETA_MAX, 3], size=(n, 4))


@pytest.fixture(scope="module")
def cartpole_certificate():
    return certify_states(get_system("cartpole"), benchmark_states(160, seed=3), 500)


def test_cartpole_step_equals_gymnasium_bit_for_bit(rng):
    cp = get_system("cartpole")
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    S = rng.uniform([-2.4, -4, -THETA_MAX, -4], [2.4, 4, THETA_MAX, 4], size=(3000, 4))
    A = rng.integers(0, 2, len(S))
    batched = step_rows(cp, S, A)
    for s, a, b in zip(S, A, batched):
        env.state = s.copy()
        env.steps_beyond_terminated = None
        env.step(int(a))
        assert np.array_equal(env.state, b) and np.array_equal(cp.step_exact(s, int(a)), b)
    # and along a long trajectory
    s = np.array([0.1, -0.2, 0.05, 0.3])
    env.state = s.copy()
    for t in range(400):
        a = int(rng.integers(2))
        env.steps_beyond_terminated = None
        env.step(a)
        s = step_rows(cp, s[None], np.array([a]))[0]
        assert np.array_equal(env.state, s), t


@pytest.mark.parametrize("name", ["cartpole", "kart", "double-integrator"])
def test_interval_images_enclose_float_steps(name, rng):
    system = get_system(name)
    low, high, _ = system.default_domain()
    lo, hi = np.array(low), np.array(high)
    c = rng.uniform(lo, hi, size=(3000, len(lo)))
    w = rng.uniform(0, 1, size=c.shape) * (hi - lo) * rng.choice([0.0, 1e-12, 1e-4, 0.03], size=(len(c), 1))
    blo, bhi = c - w, c + w
    for a in range(system.n_actions):
        ilo, ihi = box_image(system, blo, bhi, a)
        glo, ghi = box_margin(system, blo, bhi)
        for k in range(8):
            pts = blo + rng.uniform(size=c.shape) * (bhi - blo) if k > 1 else (blo if k == 0 else bhi)
            f = system.step(pts, a)
            assert np.all((f >= ilo) & (f <= ihi))
            g = system.margin(pts)
            assert np.all((g >= glo) & (g <= ghi))


def test_compiled_interval_step_encloses_float_steps(rng):
    from hjverify.certify.cartpole import _clip, _ia_step, constants

    cp = get_system("cartpole")
    c = constants(cp.params)
    out = np.empty(8)
    for _ in range(3000):
        s = rng.uniform([-2.4, -4, -THETA_MAX, -4], [2.4, 4, THETA_MAX, 4])
        w = rng.uniform(0, 1, 4) * rng.choice([0.0, 1e-10, 1e-3, 0.05]) * np.array([4.8, 8, 0.4, 8])
        box = np.stack([s - w, s + w], axis=1).reshape(-1)
        a = int(rng.integers(2))
        _ia_step(c, box, a, out)
        for _ in range(4):
            x = s + w * rng.uniform(-1, 1, 4)
            f = cp.step(x[None], a)[0]
            assert np.all((f >= out[0::2]) & (f <= out[1::2]))
        clipped = out.copy()
        if not _clip(c, clipped):
            f = cp.step(s[None], a)[0]
            assert failed(cp, f[None])[0]  # an empty clip means the whole image has failed


def test_cartpole_verdicts_are_decisive_and_witnesses_replay_in_gymnasium(cartpole_certificate):
    cert = cartpole_certificate
    counts = cert.counts()
    assert counts["undecided"] <= 0.02 * counts["n"]
    assert cert.info["rejected_witnesses"] == 0
    cp = cert.system
    safe = np.flatnonzero(cert.verdict == SAFE)
    assert len(safe) > 40
    for i in safe[::3]:
        assert survived_in_env(cp, cert.states[i], cert.witness_actions[i]) == 500
    assert np.all(survived(cp, cert.states[safe], cert.witness_actions[safe]) == 500)
    assert np.all(cert.witness_actions[cert.verdict != SAFE] == -1)
    assert np.all(cert.refuted_by[cert.verdict != UNSAFE] == -1)
    assert np.all((cert.refuted_by[cert.verdict == UNSAFE] >= 0) & (cert.refuted_by[cert.verdict == UNSAFE] <= 500))


def _exact_enumeration(system, state, max_steps, budget=100_000):
    """Every action sequence from one state, as exact float points; returns the step at which all have failed,
    or None if the frontier outgrew the budget first."""
    front = np.asarray(state, np.float64)[None]
    for t in range(1, max_steps + 1):
        nxt = np.concatenate([system.step(front, a, xp=np) for a in range(system.n_actions)])
        front = np.unique(nxt[~failed(system, nxt)], axis=0)
        if not len(front):
            return t
        if len(front) > budget:
            return None
    return None


def _greedy_margin_search(system, state, steps, width=256):
    """A beam search ranked by the margin itself (another heuristic than the certifier's): the number of steps
    its best path survives (−1 if the start has failed)."""
    beam = np.asarray(state, np.float64)[None]
    if failed(system, beam)[0]:
        return -1
    for t in range(steps):
        cand = np.concatenate([system.step(beam, a, xp=np) for a in range(system.n_actions)])
        cand = cand[~failed(system, cand)]
        if not len(cand):
            return t
        beam = cand[np.argsort(-np.asarray(system.margin(cand)))[:width]]
    return steps


def test_cartpole_refutations_hold_against_independent_searches(cartpole_certificate):
    cert = cartpole_certificate
    cp = cert.system
    unsafe = np.flatnonzero(cert.verdict == UNSAFE)
    assert len(unsafe) > 40
    checked = 0
    for i in unsafe:
        k = int(cert.refuted_by[i])
        if k <= 14:
            done = _exact_enumeration(cp, cert.states[i], k + 2)
            assert done is not None and done <= k  # plain enumeration empties no later than the proof says
            checked += 1
        assert _greedy_margin_search(cp, cert.states[i], k) < k  # no searched path outlives the proof
    assert checked > 20


def test_double_integrator_verdicts_agree_with_the_exact_kernel():
    di = get_system("double-integrator")
    states = sample_states(di, 400, seed=5)
    exact = di.exact_kernel(states)
    for horizon in (FOREVER, 120):
        cert = certify_states(di, states, horizon)
        safe, unsafe = cert.verdict == SAFE, cert.verdict == UNSAFE
        if horizon is FOREVER:  # forever: exactly the discrete viability kernel
            assert not np.any(safe & ~exact) and not np.any(unsafe & exact)
        else:
            assert np.all(survived(di, states[safe], cert.witness_actions[safe]) == horizon)
            assert not np.any(unsafe & exact)
        assert np.mean(cert.verdict == UNDECIDED) <= 0.02


def test_kart_witnesses_replay_in_kart_env():
    kart = get_system("kart")
    states = sample_states(kart, 60, seed=2)
    cert = certify_states(kart, states)  # the default horizon: Kart-v0's time limit
    assert cert.horizon == 300 and cert.counts()["undecided"] <= 3
    safe = np.flatnonzero(cert.verdict == SAFE)
    assert len(safe) > 10
    for i in safe[:8]:
        assert survived_in_env(kart, states[i], cert.witness_actions[i]) == 300
    for i in np.flatnonzero(cert.verdict == UNSAFE)[:20]:
        assert _greedy_margin_search(kart, states[i], int(cert.refuted_by[i]), width=64) < cert.refuted_by[i]


def test_bad_states_get_one_line_errors():
    cp = get_system("cartpole")
    with pytest.raises(InputError, match="row 1 is not finite"):
        certify_states(cp, [[0, 0, 0, 0], [np.nan, 0, 0, 0]])
    with pytest.raises(InputError, match="shape"):
        certify_states(cp, np.zeros((3, 3)))
    with pytest.raises(InputError, match="row 0 .* outside the domain"):
        certify_states(cp, [[3.0, 0, 0, 0]])
    with pytest.raises(InputError, match="horizon"):
        certify_states(cp, [[0, 0, 0, 0]], horizon=-3)


@pytest.mark.slow
def test_the_cartpole_benchmark_is_decided_and_every_verdict_holds():
    """README's figure: the 1500 benchmark states, every witness replayed in Gymnasium, every refutation checked
    against an independent search."""
    cp = get_system("cartpole")
    states = sample_states(cp, 1500, seed=0)
    np.testing.assert_array_equal(states, benchmark_states(1500, seed=0))
    cert = certify_states(cp, states, 500)
    assert cert.counts()["undecided"] <= 15  # 1 measured
    for i in np.flatnonzero(cert.verdict == SAFE):
        assert survived_in_env(cp, states[i], cert.witness_actions[i]) == 500
    for i in np.flatnonzero(cert.verdict == UNSAFE):
        assert _greedy_margin_search(cp, states[i], int(cert.refuted_by[i]), width=64) < cert.refuted_by[i]


def test_threaded_refutation_gives_the_serial_certificate(monkeypatch):
    from hjverify.certify import sample_states
    from hjverify.certify.threads import threaded

    cp = get_system("cartpole")
    states = sample_states(cp, 80, 7)
    monkeypatch.setenv("HJVERIFY_THREADS", "1")
    one = certify_states(cp, states, 500)
    monkeypatch.setenv("HJVERIFY_THREADS", "2")
    two = certify_states(cp, states, 500)
    assert (one.verdict == -1).sum() > 10  # the refutation stages did work
    for k in ("verdict", "refuted_by", "method"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))
    # results come back in the items' order; a stop ends the work at a prefix
    done, out = threaded(lambda x: x * x, range(50), lambda: False, n_workers=2)
    assert done == list(range(50)) and out == [x * x for x in range(50)]
    calls = iter(range(1000))
    done, out = threaded(lambda x: x, range(50), lambda: next(calls) >= 10, n_workers=2)
    assert done == list(range(len(done))) and 0 < len(done) <= 10


def test_grouping_rows_equals_numpys_unique():
    """Both paths (columns packed into one key, and rows too wide to pack, up to the merge's ±2**62 cells)."""
    from hjverify.certify.search import sorted_groups

    rng = np.random.default_rng(3)
    for i in range(60):
        n, k = int(rng.integers(1, 3000)), int(rng.integers(1, 6))
        big = [1, 10**12, 2**62] if i % 2 else [1, 10**3]
        key = rng.integers(-4, 4, size=(n, k)).astype(np.int64) * rng.choice(big, size=(1, k))
        order, starts = sorted_groups(key)
        rows, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        np.testing.assert_array_equal(key[order][starts], rows)  # the groups, in lexicographic order
        np.testing.assert_array_equal(np.sort(order), np.arange(n))  # a permutation
        labels = np.cumsum(np.isin(np.arange(n), starts)) - 1
        np.testing.assert_array_equal(labels, inv.reshape(-1)[order])  # each row in its group


def test_cartpoles_refutation_shortcuts_give_the_answers_of_the_full_runs():
    """The pole-grid abstraction's stop once it only grows, and the adaptive refutation's boxes tried several at
    a time, change no answer (run on states that reach the abstraction and on ones it cannot refute)."""
    from concurrent.futures import ThreadPoolExecutor

    from hjverify.certify import strategy_for
    from hjverify.certify.cartpole import _stage1, refute_adaptive

    cp = get_system("cartpole")
    strategy = strategy_for(cp)
    grid = strategy.grid(64)
    states = sample_states(cp, 200, seed=11)
    reached = stopped_differently = 0
    for s in states:
        frontier, count = np.empty((2 * 512 + 2, 8)), np.zeros(1, np.int64)
        k = int(_stage1(strategy.c, np.repeat(s, 2), 512, 300, frontier, count))
        if count[0] == 0 or k >= 300:
            continue
        reached += 1
        full = grid.run(frontier, int(count[0]), k, 300, grow_stop=False)
        assert grid.run(frontier, int(count[0]), k, 300) == full
        stopped_differently += full < 0
    assert reached > 50 and stopped_differently > 5  # both outcomes were compared
    with ThreadPoolExecutor(2) as pool:
        for s in states[:12]:
            serial = refute_adaptive(strategy.c, s, grid, 256, 300, max_runs=30)
            assert refute_adaptive(strategy.c, s, grid, 256, 300, max_runs=30, pool=pool) == serial


def test_the_enumeration_reports_its_steps_while_it_runs(monkeypatch):
    """A long stage tells how far it is: "enumeration, step t of H" with the states still open, refutations
    found so far counted, before the stage records them."""
    from hjverify.certify import core
    from hjverify.certify.strategy import GenericStrategy

    class EnumerationOnly(GenericStrategy):
        def stages(self, ledger):
            return [self.enumeration_stage(256)]

    monkeypatch.setattr(core, "PROGRESS_EVERY", 0.0)
    di = get_system("double-integrator")
    states = np.array([[0.0, 0.0], [0.9, 1.9], [-0.9, -1.9], [0.5, 0.0]])
    seen = []
    cert = certify_states(di, states, 12, strategy=EnumerationOnly(di), progress=lambda s, n: seen.append((s, n)))
    within = [(s, n) for s, n in seen if s.startswith("enumeration, step")]
    assert [s for s, _ in within] == [f"enumeration, step {t} of 12" for t in range(1, len(within) + 1)]
    assert within and within[-1][1] == int(np.sum(cert.verdict == UNDECIDED))  # the last count is the outcome
    assert cert.verdict[1] == UNSAFE and cert.verdict[2] == UNSAFE and [n for _, n in within] == sorted(
        (n for _, n in within), reverse=True)
