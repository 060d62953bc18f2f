"""Hypothesis properties of the grid safety Bellman operator: contraction, monotonicity, convergence.

Random small grids (random node counts and bounds inside the system's domain), random V, W, random γ; the
contraction and monotonicity properties run over every system and every kernel that applies to it.
Run the set with ``pytest -k "contraction or monoton or converge"``.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjverify import Grid, get_system, solve
from hjverify.solving.kernels import make_operator
from hjverify.solving.solver import reference_backup

from .helpers import SYSTEM_KERNELS, SYSTEMS, apply64, op64, problems


@pytest.mark.parametrize("system_name, kernel", SYSTEM_KERNELS)
@settings(max_examples=8)
@given(data=st.data())
def test_contraction_in_sup_norm(system_name, kernel, data):
    system, grid, gamma, rng = data.draw(problems(systems=(system_name,)))
    op = op64(system, grid, gamma, kernel)
    v = rng.normal(scale=2.0, size=grid.size)
    w = rng.normal(scale=2.0, size=grid.size)
    lhs = np.max(np.abs(apply64(op, v) - apply64(op, w)))
    assert lhs <= gamma * np.max(np.abs(v - w)) + 1e-12


@pytest.mark.parametrize("system_name, kernel", SYSTEM_KERNELS)
@settings(max_examples=8)
@given(data=st.data())
def test_monotone(system_name, kernel, data):
    system, grid, gamma, rng = data.draw(problems(systems=(system_name,)))
    for g in (gamma, 1.0):  # discounted and undiscounted
        op = op64(system, grid, g, kernel)
        v = rng.normal(size=grid.size)
        w = v + np.abs(rng.normal(size=grid.size))  # w >= v everywhere
        assert np.all(apply64(op, v) <= apply64(op, w) + 1e-12)


@pytest.mark.parametrize("system_name, kernel", SYSTEM_KERNELS)
@settings(max_examples=8)
@given(data=st.data())
def test_contraction_float32_kernel(system_name, kernel, data):
    system, grid, gamma, rng = data.draw(problems(systems=(system_name,)))
    op = make_operator(system, grid, gamma, "float32", kernel)
    v = rng.normal(size=grid.size).astype(np.float32)
    w = (v + rng.normal(scale=0.5, size=grid.size)).astype(np.float32)

    def t(x):
        return np.asarray(op.to_natural(op.apply(op.to_internal(jnp.asarray(x)))), dtype=np.float64)

    tol = 8 * np.finfo(np.float32).eps * max(1.0, np.abs(v).max(), np.abs(w).max())
    assert np.max(np.abs(t(v) - t(w))) <= gamma * np.max(np.abs(v.astype(np.float64) - w)) + tol


@given(problems(systems=SYSTEMS[:2]))
def test_converged_fixed_point_below_margin_and_backup_matches_reference(problem):
    system, grid, gamma, _ = problem
    sol = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-10)
    assert sol.success
    assert np.all(sol.values <= sol.margin + 1e-12)
    # JAX kernel and the independent numpy interpolation agree on one backup
    ref = reference_backup(sol.values, system, grid, gamma)
    np.testing.assert_allclose(apply64(op64(system, grid, gamma), sol.values).reshape(grid.shape), ref, atol=1e-12)
    # and the result is a fixed point to its own bound
    assert np.max(np.abs(ref - sol.values)) <= (1 - gamma) * sol.error_bound + 1e-12


@settings(max_examples=12)
@given(problems(systems=SYSTEMS[:2]), st.integers(1, 30))
def test_converge_at_geometric_rate(problem, k):
    system, grid, gamma, rng = problem
    star = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-12).values
    v0 = rng.normal(scale=1.0, size=grid.shape)
    vk = solve(system, grid, gamma=gamma, dtype="float64", initial=v0, max_iterations=k, tol=1e-300).values
    assert np.max(np.abs(vk - star)) <= gamma**k * np.max(np.abs(v0 - star)) + 1e-10


@settings(max_examples=10)
@given(problems(systems=SYSTEMS[:2]))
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
