import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjverify import Grid, get_system, solve
from hjverify.systems import CartPoleParams


def test_cartpole_matches_gymnasium_step(rng):
    system = get_system("cartpole")
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    n = 0
    worst = 0.0
    while n < 2000:
        s = rng.uniform([-2.4, -3, -0.21, -3.5], [2.4, 3, 0.21, 3.5])
        a = int(rng.integers(2))
        env.state = s.copy()
        env.steps_beyond_terminated = None
        env.step(a)
        ours = system.step(s, a)
        worst = max(worst, float(np.max(np.abs(np.asarray(env.state) - ours))))
        # failure <=> Gymnasium terminates
        term = bool(abs(env.state[0]) > env.x_threshold or abs(env.state[2]) > env.theta_threshold_radians)
        assert (system.margin(ours) < 0) == term or abs(system.margin(ours)) < 1e-12
        n += 1
    assert worst <= 1e-12


def test_cartpole_jax_path_equals_numpy(rng):
    system = get_system("cartpole")
    s = rng.uniform([-2.4, -3, -0.21, -3.5], [2.4, 3, 0.21, 3.5], size=(256, 4))
    with jax.enable_x64(True):
        f = jax.jit(jax.vmap(lambda x: system.step(x, 1, xp=jnp)))
        out = np.asarray(f(jnp.asarray(s)))
        gj = np.asarray(jax.vmap(lambda x: system.margin(x, xp=jnp))(jnp.asarray(s)))
    np.testing.assert_allclose(out, system.step(s, 1), rtol=0, atol=1e-13)
    np.testing.assert_allclose(gj, system.margin(s), rtol=0, atol=1e-15)


def test_cartpole_derived_parameters_are_not_stored():
    p = CartPoleParams(masspole=0.2, length=0.7)
    assert p.polemass_length == pytest.approx(0.14)
    assert p.total_mass == pytest.approx(1.2)


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_double_integrator_exact_kernel_small_cases():
    di = get_system("double-integrator")
    # at rest anywhere inside: safe; at the wall moving out: unsafe; braking distance v^2/2 + tau v/2
    s = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.05], [0.0, 1.3], [0.0, 1.45], [-0.2, -1.2], [1.01, 0.0]])
    assert di.exact_kernel(s).tolist() == [True, True, False, True, False, True, False]


@pytest.fixture(scope="module")
def di_solutions():
    di = get_system("double-integrator")
    out = {}
    for n in (51, 101, 201):
        grid = Grid.for_system(di, n)
        exact = di.exact_kernel(grid.states())
        for gamma in (1.0, 0.999, 0.99):
            out[n, gamma] = (solve(di, grid, gamma=gamma), exact)
    return out


def test_double_integrator_undiscounted_iou(di_solutions):
    ious = [_iou(di_solutions[n, 1.0][0].safe, di_solutions[n, 1.0][1]) for n in (51, 101, 201)]
    assert ious[-1] >= 0.97  # 0.976 measured at 201² (failure terminal, as the learner sees it)
    assert ious[0] < ious[1] < ious[2]  # the error falls with refinement
    assert all(di_solutions[n, 1.0][0].success for n in (51, 101, 201))


def test_double_integrator_discount_is_optimistic(di_solutions):
    sol1, exact = di_solutions[201, 1.0]
    fs = {}
    for gamma in (1.0, 0.999, 0.99):
        sol, _ = di_solutions[201, gamma]
        fs[gamma] = int((sol.safe & ~exact).sum())
        # the discounted safe set contains the undiscounted one (V_γ >= V_∞ up to float rounding)
        assert np.all(sol.values >= sol1.values - 1e-5)
    assert fs[1.0] < fs[0.999] < fs[0.99]


@pytest.mark.slow
def test_double_integrator_fine_grid_matches_the_exact_kernel():
    """README's figure: at 401² nodes the undiscounted grid kernel matches the exact one (IoU 0.9956)."""
    di = get_system("double-integrator")
    grid = Grid.for_system(di, 401)
    sol = solve(di, grid, gamma=1.0)
    assert sol.success
    assert _iou(sol.safe, di.exact_kernel(grid.states())) >= 0.995
