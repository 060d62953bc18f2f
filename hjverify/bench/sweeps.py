"""The sweep benchmark: every kernel family against the straightforward gather and the memory floor, in one run."""

from __future__ import annotations

import os
import platform
import time

import numpy as np
from numba import njit, prange

from ..solving import solve
from ..solving.grid import Grid
from ..solving.kernels import CPU_TWINS, get_kernel, make_operator
from ..systems import available, get_system, system_class


def time_sweeps(op, repeats: int = 5, sweeps: int = 5) -> float:
    """Best-of-``repeats`` mean seconds per sweep over ``sweeps`` consecutive sweeps (after a warm-up)."""
    step = op.make_step()
    v = op.initial()
    v = _ready(step(v)[0])
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(sweeps):
            v = step(v)[0]
        _ready(v)
        best = min(best, (time.perf_counter() - t0) / sweeps)
    return best


def _ready(v):
    if hasattr(v, "block_until_ready"):
        v.block_until_ready()
    return v


@njit(parallel=True, cache=True)
def parallel_copy(src, dst):
    """``dst[:] = src`` on every core (the bandwidth probe)."""
    n = src.shape[0]
    k = 64
    step = (n + k - 1) // k
    for b in prange(k):
        for i in range(b * step, min(n, (b + 1) * step)):
            dst[i] = src[i]


def memory_bandwidth(nbytes: int = 512 * 2**20, repeats: int = 5) -> float:
    """Bytes per second a parallel copy moves (read + write), best of ``repeats``: the bandwidth a sweep that
    streams its values in and out at best achieves on this machine."""
    src = np.ones(nbytes // 8)
    dst = np.empty_like(src)
    parallel_copy(src, dst)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        parallel_copy(src, dst)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


def device_bandwidth(nbytes: int = 512 * 2**20, repeats: int = 5) -> float | None:
    """Bytes per second JAX's default device moves in a streaming ``x + 1`` (read + write), or None when that
    device is the CPU (the host figure above applies)."""
    import jax
    import jax.numpy as jnp

    if jax.devices()[0].platform == "cpu":
        return None
    x = jnp.ones(nbytes // 4, jnp.float32)
    f = jax.jit(lambda a: a + 1.0)
    f(x).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


def kernels_of(system) -> dict[str, str]:
    """Family -> kernel name for ``system`` (a family the system has no kernel for is left out)."""
    jax_kernel = system.preferred_kernel
    return {"cpu": CPU_TWINS.get(jax_kernel, "cpu-gather"), "jax": jax_kernel, "gather": "gather"}


def bench_case(system, grid, gamma: float = 0.99, tol: float = 1e-4, solve_to_tol: bool = True,
               bandwidth: float | None = None, device_bw: float | None = None) -> dict:
    """Time the three kernel families on ``grid``, in the same run; solve to ``tol`` with the compiled and the
    JAX kernel (and the compiled one in Gauss–Seidel order). ``x floor`` compares each kernel with the memory
    floor of the processor it runs on (the host for ``cpu``, JAX's device for the others)."""
    bandwidth = bandwidth or memory_bandwidth()
    kinds = kernels_of(system)
    floor = 2 * 4 * grid.size / bandwidth  # float32 values in and out once
    dev_floor = floor if device_bw is None else 2 * 4 * grid.size / device_bw
    row = {"system": system.name, "grid": list(grid.shape), "nodes": grid.size, "actions": system.n_actions,
           "kernels": kinds, "floor_ms": 1e3 * floor, "device_floor_ms": 1e3 * dev_floor,
           "bandwidth_gb_s": bandwidth / 1e9}
    for fam, kind in kinds.items():
        op = make_operator(system, grid, gamma, "float32", kind)
        t = time_sweeps(op)
        row[f"{fam}_ms_per_sweep"] = 1e3 * t
        row[f"{fam}_updates_per_s"] = grid.size * system.n_actions / t
        row[f"{fam}_bytes_per_node"] = get_kernel(kind).estimate_bytes(system, grid, "float32",
                                                                         transient=False) / grid.size
        row[f"{fam}_x_floor"] = t / (floor if fam == "cpu" else dev_floor)
        del op
    for fam in ("cpu", "jax"):
        row[f"{fam}_speedup"] = row["gather_ms_per_sweep"] / row[f"{fam}_ms_per_sweep"]
    row["speedup"] = row["cpu_speedup"]
    if solve_to_tol:
        tiny = Grid.for_system(system, tuple(3 for _ in grid.shape))
        for kind, order in ((kinds["cpu"], "jacobi"), (kinds["cpu"], "gauss-seidel"), (kinds["jax"], "jacobi")):
            solve(system, tiny, gamma=gamma, tol=tol, kernel=kind, ordering=order)  # compile outside the timing
        for fam in ("cpu", "jax"):
            sol = solve(system, grid, gamma=gamma, tol=tol, kernel=kinds[fam])
            row[f"{fam}_sweeps_to_tol"] = sol.iterations
            row[f"{fam}_seconds_to_tol"] = sol.seconds
        sol = solve(system, grid, gamma=gamma, tol=tol, kernel=kinds["cpu"], ordering="gauss-seidel")
        row["cpu_gs_sweeps_to_tol"] = sol.iterations
        row["cpu_gs_seconds_to_tol"] = sol.seconds
    return row


def machine() -> dict:
    import jax
    import numba

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }


def bench_systems() -> list[str]:
    """Systems that declare benchmark grids (``System.bench_grids``)."""
    return [name for name in available() if system_class(name).bench_grids]


def run_bench(systems=None, quick: bool = False, progress=None) -> dict:
    """One row per (system, grid of ``System.bench_grids``); ``quick``: the first grid of each, timing only."""
    bandwidth, device_bw = memory_bandwidth(), device_bandwidth()
    rows = []
    for name in systems or bench_systems():
        system = get_system(name)
        shapes = system.bench_grids[:1] if quick else system.bench_grids
        for shape in shapes:
            grid = Grid.for_system(system, shape)
            rows.append(bench_case(system, grid, solve_to_tol=not quick, bandwidth=bandwidth, device_bw=device_bw))
            if progress:
                progress(rows[-1])
    return {"machine": machine(), "gamma": 0.99, "tol": 1e-4, "dtype": "float32",
            "bandwidth_gb_s": bandwidth / 1e9, "device_bandwidth_gb_s": device_bw and device_bw / 1e9,
            "rows": rows}


def format_table(res: dict) -> str:
    lines = [
        "| system | grid | kernels (cpu / jax / gather) | cpu ms | jax ms | gather ms | cpu speed-up | jax speed-up "
        "| floor ms | cpu × floor | jax × floor | cpu updates/s | B/node (cpu, jax) | sweeps to 1e-4 (cpu, GS) "
        "| s to 1e-4 (cpu, GS, jax) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    nan = float("nan")
    for r in res["rows"]:
        k = r["kernels"]
        lines.append(
            f"| {r['system']} | {'x'.join(map(str, r['grid']))} | {k['cpu']} / {k['jax']} / {k['gather']} | "
            f"{r['cpu_ms_per_sweep']:.2f} | {r['jax_ms_per_sweep']:.2f} | {r['gather_ms_per_sweep']:.2f} | "
            f"{r['cpu_speedup']:.1f}x | {r['jax_speedup']:.1f}x | {r['floor_ms']:.2f} | {r['cpu_x_floor']:.1f} | "
            f"{r['jax_x_floor']:.1f} | {r['cpu_updates_per_s']:.3g} | "
            f"{r['cpu_bytes_per_node']:.0f}, {r['jax_bytes_per_node']:.0f} | "
            f"{r.get('cpu_sweeps_to_tol', '-')}, {r.get('cpu_gs_sweeps_to_tol', '-')} | "
            f"{r.get('cpu_seconds_to_tol', nan):.2f}, {r.get('cpu_gs_seconds_to_tol', nan):.2f}, "
            f"{r.get('jax_seconds_to_tol', nan):.2f} |"
        )
    return "\n".join(lines)


__all__ = ["bench_case", "bench_systems", "device_bandwidth", "format_table", "kernels_of", "machine",
           "memory_bandwidth", "parallel_copy", "run_bench", "time_sweeps"]
