"""Solver edge cases: horizons, orderings, float32 rounding, empty undiscounted sets, kernel choice."""

import jax
import numpy as np
import pytest

from hjverify import Grid, InputError, get_system, solve
from hjverify.solving.solver import SolverSettings, choose_kernel, reference_backup


def test_horizon_runs_exactly_h_sweeps_and_equals_h_backups():
    di = get_system("double-integrator")
    grid = Grid.for_system(di, 101)
    sol = solve(di, grid, gamma=1.0, horizon=10, dtype="float64", sign_patience=1)
    assert sol.iterations == 10 and sol.status == "horizon" and sol.success
    v = sol.margin
    for _ in range(10):
        v = reference_backup(v, di, grid, 1.0)
    np.testing.assert_allclose(sol.values, v, atol=1e-12)


def test_gauss_seidel_with_a_horizon_is_refused():
    with pytest.raises(InputError, match="jacobi"):
        SolverSettings(gamma=1.0, horizon=10, ordering="gauss-seidel")


def test_float32_bound_is_verified_and_holds():
    """γ = 0.999, tol 1e-6 in float32: rounding stalls the sweeps; the reported bound must still hold."""
    kart = get_system("kart")
    grid = Grid.for_system(kart, (31, 25, 15))
    sol = solve(kart, grid, gamma=0.999, tol=1e-6)
    ref = solve(kart, grid, gamma=0.999, tol=1e-9, dtype="float64")
    err = np.max(np.abs(sol.values.astype(np.float64) - ref.values))
    assert sol.success and 0 < sol.error_bound <= 1e-6
    assert err <= sol.error_bound + ref.error_bound
    assert "float64" in sol.message


def test_empty_undiscounted_set_is_not_a_success():
    cp = get_system("cartpole")
    sol = solve(cp, Grid.for_system(cp, (9, 9, 11, 11)), gamma=1.0, horizon=200)
    assert sol.safe_fraction == 0 and sol.status == "empty" and not sol.success


def test_explicit_kernel_is_never_replaced():
    di = get_system("double-integrator")
    assert choose_kernel(di, SolverSettings(devices=2)) == "fused"  # auto: the preferred kernel shards
    # Gauss–Seidel: the compiled twin on a CPU (in place, striped), else the JAX gather
    expected = "cpu-gather" if jax.default_backend() == "cpu" else "gather"
    assert choose_kernel(di, SolverSettings(ordering="gauss-seidel")) == expected
    with pytest.raises(InputError, match="does not support"):
        choose_kernel(di, SolverSettings(kernel="fused", ordering="gauss-seidel"))
    with pytest.raises(InputError, match="does not support"):
        choose_kernel(get_system("cartpole"), SolverSettings(kernel="separable", devices=2))
    sol = solve(di, Grid.for_system(di, 21), gamma=0.9, kernel="weights")
    assert sol.kernel == "weights"
