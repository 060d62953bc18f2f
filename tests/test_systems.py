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


def _reference_iteration(n: int, rule: str):
    """An independent numpy value iteration of the undiscounted double integrator on the n × n default grid,
    with bilinear interpolation, under a successor rule: ``terminal`` (the solver's: a failed successor takes
    g(s')); ``terminal, failed nodes = g`` / ``= -max|g|`` / ``= continuing backup`` (the only freedom left
    that keeps every non-failed state's backup the learner's: the values failed *nodes* lend to interpolation);
    ``continuing`` (the classic rule, failed successors interpolated too: not the learner's target). Returns the
    safe set and the exact kernel on the nodes."""
    di = get_system("double-integrator")
    p, v = np.meshgrid(np.linspace(-1.2, 1.2, n), np.linspace(-2, 2, n), indexing="ij")
    g = 1 - np.abs(p)
    exit_value, failed, tau = -np.abs(g).max(), g < 0, 0.05
    succ = []
    for u in (-1, 0, 1):
        ps, vs = p + tau * v, v + tau * u
        inside = (np.abs(ps) <= 1.2) & (np.abs(vs) <= 2)
        fi = np.clip((ps + 1.2) / (2.4 / (n - 1)), 0, n - 1 - 1e-9)
        fj = np.clip((vs + 2) / (4 / (n - 1)), 0, n - 1 - 1e-9)
        i0, j0 = np.floor(fi).astype(int), np.floor(fj).astype(int)
        succ.append((1 - np.abs(ps), inside, i0, j0, fi - i0, fj - j0))
    V = g.copy()
    for _ in range(5000):
        best = np.full_like(g, -np.inf)
        for gs, inside, i0, j0, a, b in succ:
            interp = ((1 - a) * (1 - b) * V[i0, j0] + a * (1 - b) * V[i0 + 1, j0] + (1 - a) * b * V[i0, j0 + 1]
                      + a * b * V[i0 + 1, j0 + 1])
            cont = np.where(inside, interp, exit_value)
            val = cont if rule == "continuing" else np.where(gs < 0, gs, cont)
            if rule == "terminal, failed nodes = continuing backup":
                val = np.where(failed, cont, val)
            best = np.maximum(best, np.minimum(g, val))
        if rule == "terminal, failed nodes = g":
            best = np.where(failed, g, best)
        elif rule == "terminal, failed nodes = -max|g|":
            best = np.where(failed, exit_value, best)
        if np.array_equal(best, V):
            break
        V = best
    return V > 0, di.exact_kernel(np.stack([p, v], -1))


def test_the_failure_rule_and_the_validation_iou(di_solutions):
    """Why the undiscounted grid kernel is optimistic at 201² (IoU 0.976, 1.3 % of the box called safe outside
    the exact kernel): with failure terminal a doomed state's value is g at its first failed step, within one
    step's overshoot of 0 however far it is from the kernel, and interpolating that near-zero sawtooth calls
    states safe. Every rule that keeps the learner's backup on the non-failed states (only the values failed
    nodes lend to interpolation are free) stays below 0.995 and optimistic; only the continuing rule, which is
    not the learner's target, recovers 0.999 with no optimistic error."""
    safe, exact = _reference_iteration(201, "terminal")
    assert np.mean(safe != di_solutions[201, 1.0][0].safe) < 1e-3  # the solver computes this rule
    assert 0.97 < _iou(safe, exact) < 0.98 and 0.01 < np.mean(safe & ~exact) < 0.016
    for rule in ("terminal, failed nodes = g", "terminal, failed nodes = -max|g|",
                 "terminal, failed nodes = continuing backup"):
        safe, exact = _reference_iteration(201, rule)
        assert _iou(safe, exact) < 0.99 and np.mean(safe & ~exact) > 0.01, rule
    safe, exact = _reference_iteration(201, "continuing")
    assert _iou(safe, exact) >= 0.998 and not np.any(safe & ~exact)


@pytest.mark.slow
def test_double_integrator_fine_grid_matches_the_exact_kernel():
    """README's figure: at 401² nodes the undiscounted grid kernel matches the exact one (IoU 0.9956)."""
    di = get_system("double-integrator")
    grid = Grid.for_system(di, 401)
    sol = solve(di, grid, gamma=1.0)
    assert sol.success
    assert _iou(sol.safe, di.exact_kernel(grid.states())) >= 0.995
