"""``hjverify bench``: sweep speed of every kernel family against the straightforward gather, in the same run.

Per grid, side by side: the compiled CPU kernel (``cpu-separable`` / ``cpu-gather``), the JAX kernel
(``separable`` / ``fused``) and the straightforward JAX gather, with updates per second and the **memory floor**:
the time one sweep would take if it only streamed the value array in and out at the bandwidth measured in the
same run (a parallel copy of a 512 MiB buffer). On a machine where JAX sees a GPU the JAX rows run there, so the
same command gives the GPU table.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from numba import njit, prange

from .certify import certify_states, sample_states
from .certify.viability import Cells, cell_images, viability_kernel
from .errors import InputError
from .evaluate.shield import SafetyShield
from .horizon import EPISODE, FOREVER
from .options import setting
from .solving import solve
from .solving.grid import Grid
from .solving.kernels import CPU_TWINS, get_kernel, make_operator
from .systems import available, get_system, system_class, trainable


@dataclass(frozen=True)
class BenchSettings:
    """What ``hjverify bench`` measures: the sweep kernels by default, or one of the other benchmarks."""

    quick: bool = setting(False, "smallest grid of each system, timing only")
    certify: int = setting(0, "instead: certify N benchmark states per system (episode horizon and inf)",
                           metavar="N")
    train: int = setting(0, "instead: training speed, numpy updates against the torch reference (2 seeds each)",
                         metavar="EPISODES")
    shield: int = setting(0, "instead: run the shield for EPISODES episodes with a random nominal policy",
                          metavar="EPISODES")
    cells: bool = setting(False, "instead: build each system's inner and outer viability kernels from scratch, "
                          "timed")
    startup: int = setting(0, "instead: time N runs each of `hjverify --help` and a usage error in fresh processes",
                           metavar="N")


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


# ---------------------------------------------------------------------------------------------------------
# Certified truth: decisiveness and speed of `certify`, failures and cost of the shield

def bench_certify(name: str, n: int, horizon=EPISODE, seed: int = 0) -> dict:
    """Certify ``n`` benchmark states (after one warm-up state, so compilation is not timed)."""
    system = get_system(name)
    states = sample_states(system, n, seed)
    certify_states(system, states[:1], horizon)  # compile, prove and keep what the strategy needs
    cert = certify_states(system, states, horizon)
    s = cert.summary()
    return {"system": name, "horizon": s["horizon"], "n": s["n"], "safe": s["safe"], "unsafe": s["unsafe"],
            "undecided": s["undecided"], "undecided_fraction": s["undecided_fraction"], "seconds": s["seconds"],
            "states_per_second": s["states_per_second"], "rejected_witnesses": cert.info["rejected_witnesses"]}


def bench_cells(name: str, shape=None) -> dict:
    """Build the inner and outer viability kernels of ``name`` from scratch (images, then both iterations to their
    fixed points) on ``shape`` cells (default ``System.viability_cells``, for CartPole one cell between the default
    grid's nodes); nothing is read from or written to the cache."""
    system = get_system(name)
    if shape is None:
        shape = system.viability_cells or tuple(n - 1 for n in Grid.for_system(system).shape)
    cells = Cells.for_system(system, tuple(shape))
    viability_kernel(system, Cells.for_system(system, tuple(2 for _ in shape)))  # compile the compiled loops
    t0 = time.perf_counter()
    images = cell_images(system, cells)
    t1 = time.perf_counter()
    kern = viability_kernel(system, cells, images=images)
    t2 = time.perf_counter()
    s = kern.summary()
    return {"system": name, "cells": list(cells.shape), "n_cells": cells.size, "actions": system.n_actions,
            "image_seconds": t1 - t0, "kernel_seconds": t2 - t1, "seconds": t2 - t0,
            "inner_iterations": s["inner_iterations"], "outer_iterations": s["outer_iterations"],
            "invariant_fraction": s["invariant_fraction"], "outer_removed_fraction": s["outer_removed_fraction"]}


def bench_shield(name: str, episodes: int, seed: int = 0) -> dict:
    """``episodes`` shielded episodes of the system's environment under a uniformly random nominal policy."""
    system = get_system(name)
    env = SafetyShield(gym.make(system.env_id))
    rng = np.random.default_rng(seed)
    failures = guaranteed = steps = overrides = 0
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for ep in range(episodes):
        _, info = env.reset(seed=seed + ep)
        guaranteed += info["shield"]["guaranteed"]
        done = False
        while not done:
            _, _, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
            steps += 1
            overrides += info["shield"]["overridden"]
            failures += bool(term) and info["shield"]["guaranteed"]
            done = term or trunc
    seconds = time.perf_counter() - t0
    return {"system": name, "episodes": episodes, "certified_starts": guaranteed, "failures": failures,
            "steps": steps, "shield_rate": overrides / max(steps, 1), "us_per_step": 1e6 * seconds / max(steps, 1),
            "seconds": seconds}


def bench_training(name: str, episodes: int, seeds: int = 2) -> dict:
    """Training speed of the numpy updates against the torch reference, side by side in one run (alternating,
    same seeds and recipe ``paper``): environment steps per second, and the learning curve each path gives."""
    import torch

    from .agent.config import RECIPES, TrainConfig
    from .learning.train import train

    torch.set_num_threads(1)
    rows = []
    for seed in range(seeds):
        for updates in ("torch", "numpy"):
            cfg = TrainConfig(**RECIPES["paper"], episodes=episodes, seed=seed, updates=updates)
            res = train(name, cfg)
            s = res.summary()
            rows.append({"seed": seed, "updates": updates, "env_steps": s["env_steps"], "seconds": s["seconds"],
                         "steps_per_second": s["steps_per_second"], "mean_return": s["mean_return"],
                         "failures": s["failures"], "returns": s["returns"]})
    by = {u: [r for r in rows if r["updates"] == u] for u in ("torch", "numpy")}
    sps = {u: sum(r["env_steps"] for r in v) / sum(r["seconds"] for r in v) for u, v in by.items()}
    return {"system": name, "episodes": episodes, "seeds": seeds, "rows": rows, "steps_per_second": sps,
            "speedup": sps["numpy"] / sps["torch"]}


# ---------------------------------------------------------------------------------------------------------
# One entry point and the tables it prints


def run(systems: list[str], settings: BenchSettings, progress=None) -> dict:
    """The benchmark ``settings`` selects, on ``systems`` (default: every system with benchmark grids, or the
    systems each other benchmark applies to)."""
    systems = [system_class(n).name for n in systems]  # module:Class references register their system
    for name in systems:
        if name not in bench_systems():
            raise InputError(f"no benchmark grids for {name!r}; choose from {', '.join(bench_systems())}",
                             param="systems")
    if settings.startup:
        return {"machine": machine(), "startup": bench_startup(settings.startup)}
    if settings.train:
        return {"machine": machine(), "training": [bench_training(n, settings.train) for n in systems or ["cartpole"]]}
    if settings.certify or settings.shield or settings.cells:
        return _certified(systems or ["cartpole", "kart", "double-integrator"], settings)
    return run_bench(systems or None, quick=settings.quick, progress=progress)


def _certified(names: list[str], settings: BenchSettings) -> dict:
    out = {"machine": machine(), "certify": [], "shield": [], "cells": []}
    for name in names if settings.cells else []:
        out["cells"].append(bench_cells(name))
    for name in names if settings.certify else []:
        for horizon in (EPISODE, FOREVER) if get_system(name).episode_steps else (FOREVER,):
            out["certify"].append(bench_certify(name, settings.certify, horizon))
    for name in [n for n in names if n in trainable()] if settings.shield else []:
        out["shield"].append(bench_shield(name, settings.shield))
    return out


def bench_startup(n: int) -> list[dict]:
    """Wall seconds of ``hjverify --help`` and of a usage error (``hjverify solve cartpol``), each run ``n`` times in
    a fresh interpreter: what a user waits for before the command answers."""
    import subprocess
    import sys

    rows = []
    for argv in (["--help"], ["solve", "cartpol"]):
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "hjverify", *argv], capture_output=True, check=False)
            times.append(time.perf_counter() - t0)
        rows.append({"command": "hjverify " + " ".join(argv), "runs": n, "median_s": float(np.median(times)),
                     "max_s": float(np.max(times))})
    return rows


def format_result(res: dict) -> str:
    """The Markdown tables of any :func:`run` result."""
    if "startup" in res:
        return "\n".join(["| command | runs | median s | max s |", "|---|---|---|---|"]
                         + [f"| `{r['command']}` | {r['runs']} | {r['median_s']:.2f} | {r['max_s']:.2f} |"
                            for r in res["startup"]])
    if "training" in res:
        return format_training(res)
    if "rows" in res:
        m = res["machine"]
        dev = res.get("device_bandwidth_gb_s")
        head = (f"machine: {m['cpus']} CPUs ({m['numba_threads']} threads for the compiled kernels), "
                f"{m['processor']}, {m['platform']}, jax {m['jax']} on {m['device']}; memory floor at "
                f"{res['bandwidth_gb_s']:.1f} GB/s (host)" + (f", {dev:.0f} GB/s (device)" if dev else ""))
        return head + "\n" + format_table(res)
    return format_certified(res)


def format_training(res: dict) -> str:
    lines = ["| system | episodes x seeds | updates | env steps/s | speed-up | mean return per seed | failures per "
             "seed |", "|---|---|---|---|---|---|---|"]
    for t in res["training"]:
        for u in ("torch", "numpy"):
            rows = [r for r in t["rows"] if r["updates"] == u]
            returns = ", ".join(f"{r['mean_return']:.1f}" for r in rows)
            failures = ", ".join(str(r["failures"]) for r in rows)
            speedup = t["speedup"] if u == "numpy" else 1.0
            lines.append(f"| {t['system']} | {t['episodes']} x {t['seeds']} | {u} | {t['steps_per_second'][u]:.0f} | "
                         f"{speedup:.2f}x | {returns} | {failures} |")
    return "\n".join(lines)


def format_certified(res: dict) -> str:
    lines = []
    if res["certify"]:
        lines += ["| system | horizon | states | safe | unsafe | undecided | states/s |", "|---|---|---|---|---|---|---|"]
        for r in res["certify"]:
            lines.append(f"| {r['system']} | {'inf' if r['horizon'] is None else r['horizon']} | {r['n']} | "
                         f"{r['safe']} | {r['unsafe']} | {r['undecided']} ({100 * r['undecided_fraction']:.2f} %) | "
                         f"{r['states_per_second']:.0f} |")
    if res["cells"]:
        lines += ["| system | cells | actions | images s | kernels s | inner / outer iterations | invariant | "
                  "removed |", "|---|---|---|---|---|---|---|---|"]
        for r in res["cells"]:
            lines.append(f"| {r['system']} | {'x'.join(map(str, r['cells']))} | {r['actions']} | "
                         f"{r['image_seconds']:.1f} | {r['kernel_seconds']:.1f} | {r['inner_iterations']} / "
                         f"{r['outer_iterations']} | {100 * r['invariant_fraction']:.1f} % | "
                         f"{100 * r['outer_removed_fraction']:.1f} % |")
    if res["shield"]:
        lines += ["| environment | episodes | certified starts | failures | shield rate | µs / step |",
                  "|---|---|---|---|---|---|"]
        for r in res["shield"]:
            lines.append(f"| {r['system']} | {r['episodes']} | {r['certified_starts']} | {r['failures']} | "
                         f"{100 * r['shield_rate']:.1f} % | {r['us_per_step']:.0f} |")
    return "\n".join(lines)


__all__ = ["BenchSettings", "bench_case", "bench_cells", "bench_certify", "bench_shield", "bench_training",
           "format_result", "machine", "memory_bandwidth", "run", "run_bench"]
