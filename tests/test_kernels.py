"""Every fast path agrees with the reference gather operator; sharding, memory refusal, GPU path."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjverify import Grid, get_system, solve
from hjverify.solving.kernels import CPU_TWINS, get_kernel, make_operator
from hjverify.solving.solver import SolverSettings, choose_kernel, reference_backup

from .helpers import SYSTEMS, kernels_for


@settings(max_examples=15)
@given(st.sampled_from(SYSTEMS), st.integers(0, 2**31 - 1), st.floats(0.1, 0.999))
def test_fast_kernels_agree_with_reference(name, seed, gamma):
    system = get_system(name)
    kinds = kernels_for(system)
    rng = np.random.default_rng(seed)
    d = system.state_dim
    shape = tuple(int(n) for n in rng.integers(3, 8 if d <= 3 else 6, size=d))
    grid = Grid.for_system(system, shape)
    v = rng.normal(size=grid.size).astype(np.float32)
    ref = reference_backup(v.reshape(shape).astype(np.float64), system, grid, gamma).reshape(-1)
    for kind in kinds:
        op = make_operator(system, grid, gamma, "float32", kind)
        out = np.asarray(op.to_natural(op.apply(op.to_internal(jnp.asarray(v)))), dtype=np.float64)
        step = np.asarray(op.to_natural(op.make_step()(op.to_internal(jnp.asarray(v)))[0]), dtype=np.float64)
        tol = 8 * np.finfo(np.float32).eps * max(1.0, np.abs(v).max())
        np.testing.assert_allclose(out, ref, atol=tol, err_msg=kind)
        np.testing.assert_allclose(step, ref, atol=tol, err_msg=kind)


def test_separable_solve_equals_gather_solve():
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, (9, 9, 11, 11))
    a = solve(cp, grid, gamma=0.95, kernel="gather")
    b = solve(cp, grid, gamma=0.95, kernel="separable")
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.values, b.values, atol=1e-6)


def test_separable_refuses_a_system_without_the_structure():
    kart = get_system("kart")
    with pytest.raises(ValueError, match="separable"):
        make_operator(kart, Grid.for_system(kart, 5), 0.9, "float32", "separable")


def test_memory_estimate_refuses_what_cannot_fit():
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, 201)  # 1.6e9 nodes
    need = get_kernel("separable").estimate_bytes(cp, grid, "float32")
    assert need > 24 * 2**30
    with pytest.raises(MemoryError, match="GiB"):
        solve(cp, grid)
    with pytest.raises(MemoryError, match="available"):
        solve(cp, Grid.for_system(cp, 9), memory_limit=1000)


SHARD_SCRIPT = """
import numpy as np, jax
from hjverify import get_system, Grid, solve
assert len(jax.devices()) == 2, jax.devices()
for name, shape in (("kart", (21, 15, 9)), ("double-integrator", (41, 33))):
    s = get_system(name); g = Grid.for_system(s, shape)
    a = solve(s, g, gamma=0.95, kernel="gather"); b = solve(s, g, gamma=0.95, devices=2)
    assert a.iterations == b.iterations, (a.iterations, b.iterations)
    assert np.array_equal(a.values, b.values), np.abs(a.values - b.values).max()
print("ok")
"""


def test_sharded_solve_equals_single_device():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("ok")


@pytest.mark.gpu
@pytest.mark.skipif(not any(d.platform == "gpu" for d in jax.devices()), reason="no GPU visible to JAX")
def test_gpu_sweep_matches_cpu():
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, (11, 11, 13, 13))
    gpu = solve(cp, grid, gamma=0.95)
    with jax.default_device(jax.devices("cpu")[0]):
        cpu = solve(cp, grid, gamma=0.95)
    np.testing.assert_allclose(gpu.values, cpu.values, atol=1e-5)


def test_gauss_seidel_same_fixed_point_fewer_sweeps():
    di = get_system("double-integrator")
    grid = Grid.for_system(di, 101)
    a = solve(di, grid, gamma=0.99, dtype="float64", tol=1e-9)
    b = solve(di, grid, gamma=0.99, dtype="float64", tol=1e-9, ordering="gauss-seidel")
    assert a.success and b.success
    np.testing.assert_allclose(a.values, b.values, atol=2e-9)  # both within their 1e-9 bounds of V*
    assert b.iterations < a.iterations


# ---------------------------------------------------------------------------------------------------------
# The compiled CPU kernels (cpu-separable, cpu-gather)

CPU_CASES = [("cartpole", (9, 9, 13, 13), "cpu-separable"), ("cartpole", (7, 7, 9, 9), "cpu-gather"),
             ("kart", (21, 15, 9), "cpu-gather"), ("double-integrator", (61, 61), "cpu-gather")]


@pytest.mark.parametrize("name, shape, kernel", CPU_CASES)
def test_compiled_kernels_reach_the_reference_fixed_point_in_both_orders(name, shape, kernel):
    """Jacobi and (parallel, red/black-striped) Gauss–Seidel sweeps of the compiled kernels converge to the
    reference gather's fixed point within the tolerance, with the float64-verified bound; Gauss–Seidel is
    deterministic (two runs give the same bits) and takes no more sweeps."""
    s = get_system(name)
    grid = Grid.for_system(s, shape)
    ref = solve(s, grid, gamma=0.95, dtype="float64", tol=1e-9, kernel="gather")
    jac = solve(s, grid, gamma=0.95, dtype="float64", tol=1e-9, kernel=kernel)
    gs = solve(s, grid, gamma=0.95, dtype="float64", tol=1e-9, kernel=kernel, ordering="gauss-seidel")
    gs2 = solve(s, grid, gamma=0.95, dtype="float64", tol=1e-9, kernel=kernel, ordering="gauss-seidel")
    for sol in (ref, jac, gs):
        assert sol.success and sol.verified_bound <= 1e-9, sol.message
    np.testing.assert_allclose(jac.values, ref.values, atol=2e-9)
    np.testing.assert_allclose(gs.values, ref.values, atol=2e-9)
    np.testing.assert_array_equal(gs.values, gs2.values)
    assert gs.iterations <= jac.iterations
    np.testing.assert_array_equal(jac.box_exit_fraction, ref.box_exit_fraction)


def test_auto_runs_the_compiled_twin_on_a_cpu_and_the_jax_kernel_where_it_must():
    cp = get_system("cartpole")
    if jax.default_backend() == "cpu":
        assert choose_kernel(cp, SolverSettings()) == CPU_TWINS[cp.preferred_kernel] == "cpu-separable"
        assert choose_kernel(get_system("kart"), SolverSettings()) == "cpu-gather"
    assert choose_kernel(cp, SolverSettings(devices=2)) == "gather"  # sharding: a JAX kernel
    with pytest.raises(ValueError, match="does not support devices = 2"):
        choose_kernel(cp, SolverSettings(devices=2, kernel="cpu-separable"))


def test_cpu_separable_stores_nothing_per_node_and_fits_81_to_the_fourth():
    """The fused CartPole kernel keeps no [A, N] table: its tables grow with nx·nv and nθ·nθ̇ only, and its
    memory estimate at 81⁴ (43 M nodes) is two float32 value arrays and a bool per node during the sweeps."""
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, (31, 31, 41, 41))
    op = make_operator(cp, grid, 0.99, "float32", "cpu-separable")
    table_bytes = sum(np.asarray(a).nbytes for a in op.tables)
    assert table_bytes < 0.25 * 4 * grid.size, table_bytes  # under a quarter of one value array
    big = Grid.for_system(cp, 81)
    steady = get_kernel("cpu-separable").estimate_bytes(cp, big, "float32", transient=False)
    assert steady <= (2 * 4 + 1) * big.size * 1.01
    assert get_kernel("cpu-separable").estimate_bytes(cp, big, "float32") < 2 * 2**30


@pytest.mark.parametrize("name, shape, kernel", CPU_CASES)
def test_compiled_sweeps_report_the_change_of_the_stored_values_exactly(name, shape, kernel):
    """The reported sup-norm change is ‖v_new − v‖∞ of the stored (float32) values, bit for bit, so a sweep that
    changes nothing reports 0 and the stop rule sees the rounding the values really have."""
    s = get_system(name)
    op = make_operator(s, Grid.for_system(s, shape), 0.9, "float32", kernel)
    step = op.make_step()
    v = op.initial()
    for _ in range(30):
        vn, change, same = step(v)
        assert vn.dtype == np.float32
        assert change == float(np.max(np.abs(vn - v)))
        assert same == bool(np.all((vn > 0) == (v > 0)))
        v = vn


class _ActionGainCartPole(type(get_system("cartpole"))):
    """CartPole with x' = x + τ_a·ẋ, τ depending on the action: not the separable structure."""

    def step(self, state, action, xp=np):
        out = super().step(state, action, xp)
        x = state[..., 0] + (0.02 if int(action) == 0 else 0.04) * state[..., 1]
        return xp.stack([x, out[..., 1], out[..., 2], out[..., 3]], axis=-1)


def test_separable_kernels_refuse_an_action_dependent_x_gain_and_the_gather_computes_it():
    s = _ActionGainCartPole()
    grid = Grid.for_system(s, (7, 9, 11, 9))
    for kernel in ("separable", "cpu-separable"):
        with pytest.raises(ValueError, match="depends on the action"):
            make_operator(s, grid, 0.9, "float64", kernel)
    v = np.random.default_rng(0).normal(size=grid.size)
    ref = reference_backup(v.reshape(grid.shape), s, grid, 0.9).reshape(-1)
    with jax.enable_x64(True):
        op = make_operator(s, grid, 0.9, "float64", "cpu-gather")
        np.testing.assert_allclose(op.to_natural(op.apply(op.to_internal(v))), ref, atol=1e-12)


@pytest.mark.parametrize("name, shape, kernel", [("kart", (77, 49, 29), "cpu-gather"),
                                                 ("double-integrator", (401, 401), "cpu-gather"),
                                                 ("cartpole", (21, 21, 25, 25), "cpu-separable")])
def test_memory_estimate_of_the_compiled_kernels_covers_a_solve(name, shape, kernel):
    """What ``check_memory`` relies on: the estimate bounds the arrays a solve allocates (float32 sweeps, then
    the float64 verification), measured with tracemalloc."""
    import tracemalloc

    s = get_system(name)
    grid = Grid.for_system(s, shape)
    solve(s, Grid.for_system(s, tuple(3 for _ in shape)), kernel=kernel)  # compile and import outside the count
    tracemalloc.start()
    try:
        solve(s, grid, gamma=0.99, kernel=kernel, max_iterations=3)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= get_kernel(kernel).estimate_bytes(s, grid, "float32"), peak
