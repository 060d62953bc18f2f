import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hjverify  # noqa: F401  (registers hjverify/Kart-v0)
from hjverify import Grid, get_system, solve
from hjverify.plotting import plot_solutions
from hjverify.systems.kart import ACCELERATION, STEERING, KartParams, kart_rk4


def test_env_passes_gymnasium_checker():
    env = gym.make("hjverify/Kart-v0", render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=3)
    img = env.render()
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    assert img.std() > 10  # something is drawn


def test_env_step_equals_system_dynamics(rng):
    system = get_system("kart")
    env = gym.make("hjverify/Kart-v0").unwrapped
    env.reset(seed=0)
    for _ in range(300):
        s = rng.uniform([-3.3, -1.0, 2.0], [3.3, 1.0, 16.0])
        a = int(rng.integers(15))
        env.reset(options={"state": s})
        obs, reward, term, trunc, info = env.step(a)
        expect = system.step(s, a)
        np.testing.assert_allclose(env.state, expect, rtol=0, atol=0)
        np.testing.assert_allclose(obs, expect.astype(np.float32), rtol=0, atol=0)
        assert term == (system.margin(expect) < 0) and not trunc
        assert reward == pytest.approx(float(kart_rk4(s, a, system.params)[1]), abs=0)


def test_env_seeding_is_reproducible():
    a = gym.make("hjverify/Kart-v0")
    b = gym.make("hjverify/Kart-v0")
    oa, _ = a.reset(seed=42)
    ob, _ = b.reset(seed=42)
    np.testing.assert_array_equal(oa, ob)
    a.action_space.seed(1)
    acts = [a.action_space.sample() for _ in range(20)]
    for act in acts:
        ra = a.step(act)
        rb = b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        if ra[2]:
            break


def test_env_truncates_at_time_limit():
    env = gym.make("hjverify/Kart-v0", max_episode_steps=5)
    env.reset(seed=0, options={"state": [0.0, 0.0, 2.0]})
    for _ in range(5):
        _, _, term, trunc, _ = env.step(7)  # straight steering, coast: stays on track for 5 steps at 2 m/s
        assert not term
    assert trunc


def test_rk4_agrees_with_400_fine_substeps(rng):
    p = KartParams()
    s = rng.uniform([-3.0, -0.8, 3.0], [3.0, 0.8, 15.0], size=(200, 3))
    for a in (0, 4, 7, 13):
        rk, ds = kart_rk4(s, a, p)
        fine = KartParams(dt=p.dt / 400)
        x, total = s.copy(), 0.0
        for _ in range(400):
            x, d = kart_rk4(x, a, fine)
            total = total + d
        # the curvature saturation is not smooth, so RK4 is only first-order across it: 5 mm, 5 mrad
        np.testing.assert_allclose(rk, x, atol=5e-3)
        np.testing.assert_allclose(ds, total, atol=5e-3)


def test_parameters_are_frozen_and_derived():
    p = KartParams(radius=20.0, a_lat=9.81)
    assert p.curvature == pytest.approx(0.05)
    assert p.steady_speed_limit == pytest.approx(np.sqrt(196.2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.radius = 3.0
    assert len(STEERING) * len(ACCELERATION) == get_system("kart").n_actions == 15


@pytest.fixture(scope="module")
def kart_solutions():
    kart = get_system("kart")
    grid = Grid.for_system(kart, (39, 25, 15))
    return solve(kart, grid, gamma=0.99), solve(kart, grid, gamma=1.0)


def test_kart_physical_sanity(kart_solutions):
    sol, sol1 = kart_solutions
    assert sol.success and sol1.success
    kart = sol.system
    # centred and aligned at low speed: safe under both truths
    for v in (2.0, 4.0, 8.0):
        assert sol1.value_at(np.array([0.0, 0.0, v])) > 0.5
    # 16 m/s on a 12 m corner (steady limit 12 m/s): safe only by braking
    s = np.array([0.0, 0.0, 16.0])
    assert sol1.value_at(s) > 0
    q = sol1.q_values()[:, :, :, :]
    from hjverify.solving.interpolation import interpolate

    q_at = np.array([interpolate(q[a], sol1.grid, s) for a in range(15)])
    brake = [a for a in range(15) if ACCELERATION[a % 3] < 0]
    assert np.argmax(q_at) in brake
    # without braking (coast or throttle, best steering each step) the kart leaves the track
    x = s.copy()
    fail = False
    for _ in range(60):
        cands = [kart.step(x, a) for a in range(15) if ACCELERATION[a % 3] >= 0]
        x = max(cands, key=lambda c: float(sol1.value_at(c)) if np.isfinite(sol1.value_at(c)) else -9)
        if kart.margin(x) < 0:
            fail = True
            break
    assert fail
    # far inside, pointing inwards at top speed: doomed
    assert sol1.value_at(np.array([3.0, 0.8, 16.0])) < 0


def test_kart_gamma_gap_is_optimistic(kart_solutions):
    sol, sol1 = kart_solutions
    assert np.all(sol.values >= sol1.values - 1e-5)
    gap = np.mean(sol.safe & ~sol1.safe)
    assert 0 <= gap < 0.05


def test_plot_makes_pngs(kart_solutions, tmp_path):
    paths = plot_solutions(list(kart_solutions), tmp_path)
    assert len(paths) == 4
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
