"""Hypothesis properties of the grid safety Bellman operator: contraction, monotonicity, convergence.

Random small grids (random node counts and bounds inside the system's domain), random V, W, random γ.
Run the set with ``pytest -k "contraction or monoton or converge"``.
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from hjverify import Grid, get_system, solve
from hjverify.solver import GridOperator, reference_backup

SYSTEMS = ["double-integrator", "cartpole"]


@st.composite
def problems(draw, systems=tuple(SYSTEMS)):
    name = draw(st.sampled_from(systems))
    system = get_system(name)
    low, high, _ = system.default_domain()
    d = len(low)
    nmax = 9 if d <= 2 else (6 if d == 3 else 4)
    shape = tuple(draw(st.integers(2, nmax)) for _ in range(d))
    scale = draw(st.floats(0.3, 1.0))  # shrink the box around its centre
    lo = tuple((l + h) / 2 - scale * (h - l) / 2 for l, h in zip(low, high))
    hi = tuple((l + h) / 2 + scale * (h - l) / 2 for l, h in zip(low, high))
    gamma = draw(st.floats(0.05, 0.995))
    seed = draw(st.integers(0, 2**31 - 1))
    return system, Grid(lo, hi, shape), gamma, np.random.default_rng(seed)


def _f64(op: GridOperator, v: np.ndarray) -> np.ndarray:
    with jax.enable_x64(True):
        return np.asarray(op.apply(jnp.asarray(v.reshape(-1))))


def _op64(system, grid, gamma):
    with jax.enable_x64(True):
        return GridOperator(system, grid, gamma, "float64")


@given(problems())
def test_contraction_in_sup_norm(problem):
    system, grid, gamma, rng = problem
    op = _op64(system, grid, gamma)
    v = rng.normal(scale=2.0, size=grid.size)
    w = rng.normal(scale=2.0, size=grid.size)
    lhs = np.max(np.abs(_f64(op, v) - _f64(op, w)))
    assert lhs <= gamma * np.max(np.abs(v - w)) + 1e-12


@given(problems())
def test_contraction_float32_kernel(problem):
    system, grid, gamma, rng = problem
    op = GridOperator(system, grid, gamma, "float32")
    v = rng.normal(size=grid.size).astype(np.float32)
    w = (v + rng.normal(scale=0.5, size=grid.size)).astype(np.float32)
    tv = np.asarray(op.apply(jnp.asarray(v)), dtype=np.float64)
    tw = np.asarray(op.apply(jnp.asarray(w)), dtype=np.float64)
    tol = 8 * np.finfo(np.float32).eps * max(1.0, np.abs(v).max(), np.abs(w).max())
    assert np.max(np.abs(tv - tw)) <= gamma * np.max(np.abs(v.astype(np.float64) - w)) + tol


@given(problems())
def test_monotone(problem):
    system, grid, gamma, rng = problem
    op = _op64(system, grid, gamma)
    v = rng.normal(size=grid.size)
    w = v + np.abs(rng.normal(size=grid.size))  # w >= v everywhere
    assert np.all(_f64(op, v) <= _f64(op, w) + 1e-12)


@given(problems())
def test_monotone_undiscounted(problem):
    system, grid, _, rng = problem
    op = _op64(system, grid, 1.0)
    v = rng.normal(size=grid.size)
    w = v + np.abs(rng.normal(size=grid.size))
    assert np.all(_f64(op, v) <= _f64(op, w) + 1e-12)


@given(problems())
def test_converged_fixed_point_below_margin_and_backup_matches_reference(problem):
    system, grid, gamma, _ = problem
    sol = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-10)
    assert sol.success
    g = sol.margin
    assert np.all(sol.values <= g + 1e-12)
    # JAX kernel and the independent numpy interpolation agree on one backup
    op = _op64(system, grid, gamma)
    ref = reference_backup(sol.values, system, grid, gamma)
    np.testing.assert_allclose(_f64(op, sol.values).reshape(grid.shape), ref, atol=1e-12)
    # and the result is a fixed point to its own bound
    assert np.max(np.abs(ref - sol.values)) <= (1 - gamma) * sol.error_bound + 1e-12


@given(problems(), st.integers(1, 30))
def test_converge_at_geometric_rate(problem, k):
    system, grid, gamma, rng = problem
    star = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-12).values
    v0 = rng.normal(scale=1.0, size=grid.shape)
    vk = solve(system, grid, gamma=gamma, dtype="float64", initial=v0, max_iterations=k, tol=1e-300).values
    err0 = np.max(np.abs(v0 - star))
    errk = np.max(np.abs(vk - star))
    assert errk <= gamma**k * err0 + 1e-10


@given(problems())
def test_converge_a_posteriori_bound_holds_in_float32(problem):
    system, grid, gamma, _ = problem
    star = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-12).values
    for k in (1, 3, 10):
        sol = solve(system, grid, gamma=gamma, max_iterations=k, tol=1e-300)  # float32
        err = np.max(np.abs(sol.values.astype(np.float64) - star))
        slack = 16 * np.finfo(np.float32).eps * max(1.0, np.abs(star).max()) / (1 - gamma)
        assert err <= sol.error_bound + slack


def test_max_iterations_is_honoured_exactly():
    system = get_system("double-integrator")
    grid = Grid.for_system(system, 31)
    for k in (0, 1, 7, 26, 51):
        sol = solve(system, grid, gamma=0.99, max_iterations=k, tol=1e-300)
        assert sol.iterations == k
        assert len(sol.residuals) == k
        assert not sol.success and sol.status == "max_iterations"


def test_undiscounted_iterates_decrease_from_margin():
    system = get_system("double-integrator")
    grid = Grid.for_system(system, 41)
    prev = solve(system, grid, gamma=1.0, max_iterations=0).values
    for k in (1, 5, 20):
        cur = solve(system, grid, gamma=1.0, max_iterations=k).values
        assert np.all(cur <= prev + 1e-7)
        prev = cur
