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
from hjverify.kernels import get_kernel, make_operator
from hjverify.solver import reference_backup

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
    a = solve(s, g, gamma=0.95); b = solve(s, g, gamma=0.95, devices=2)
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
