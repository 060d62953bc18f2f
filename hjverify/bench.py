"""``hjverify bench``: sweep speed of the fast kernels against the straightforward gather, in the same run."""

from __future__ import annotations

import platform
import time


def time_sweeps(op, repeats: int = 3, sweeps: int = 5) -> float:
    """Best-of-``repeats`` mean seconds per sweep over ``sweeps`` consecutive sweeps (after a warm-up)."""
    step = op.make_step()
    v = op.initial()
    v = step(v)[0]
    v.block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(sweeps):
            v = step(v)[0]
        v.block_until_ready()
        best = min(best, (time.perf_counter() - t0) / sweeps)
    return best


def bench_case(system, grid, gamma: float = 0.99, tol: float = 1e-4, solve_to_tol: bool = True) -> dict:
    """Time the system's preferred kernel and the reference gather on ``grid``, in the same run."""
    from .kernels import get_kernel, make_operator
    from .solver import solve

    fast = system.preferred_kernel
    row = {"system": system.name, "grid": list(grid.shape), "nodes": grid.size, "actions": system.n_actions,
           "fast_kernel": fast}
    for kind in dict.fromkeys([fast, "gather"]):
        op = make_operator(system, grid, gamma, "float32", kind)
        t = time_sweeps(op)
        row[f"{kind}_ms_per_sweep"] = 1e3 * t
        row[f"{kind}_updates_per_s"] = grid.size * system.n_actions / t
        row[f"{kind}_bytes_per_node"] = get_kernel(kind).estimate_bytes(system, grid, "float32", transient=False) / grid.size
        del op
    row["speedup"] = row["gather_ms_per_sweep"] / row[f"{fast}_ms_per_sweep"]
    if solve_to_tol:
        for kind in dict.fromkeys([fast, "gather"]):
            sol = solve(system, grid, gamma=gamma, tol=tol, kernel=kind)
            row[f"{kind}_sweeps_to_tol"] = sol.iterations
            row[f"{kind}_seconds_to_tol"] = sol.seconds
    return row


def machine() -> dict:
    import os

    import jax

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }


def bench_systems() -> list[str]:
    """Systems that declare benchmark grids (``System.bench_grids``)."""
    from .systems import available, get_system

    return [name for name in available() if get_system(name).bench_grids]


def run_bench(systems=None, quick: bool = False, progress=None) -> dict:
    """One row per (system, grid of ``System.bench_grids``); ``quick``: the first grid of each only."""
    from .grid import Grid
    from .systems import get_system

    rows = []
    for name in systems or bench_systems():
        system = get_system(name)
        shapes = system.bench_grids[:1] if quick else system.bench_grids
        for shape in shapes:
            grid = Grid.for_system(system, shape)
            rows.append(bench_case(system, grid, solve_to_tol=not quick))
            if progress:
                progress(rows[-1])
    return {"machine": machine(), "gamma": 0.99, "tol": 1e-4, "dtype": "float32", "rows": rows}


def format_table(res: dict) -> str:
    lines = [
        "| system | grid | kernel | ms/sweep | gather ms/sweep | speed-up | updates/s | B/node | sweeps to 1e-4 | s to 1e-4 (gather) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        k = r["fast_kernel"]
        lines.append(
            f"| {r['system']} | {'x'.join(map(str, r['grid']))} | {k} | {r[f'{k}_ms_per_sweep']:.2f} | "
            f"{r['gather_ms_per_sweep']:.2f} | {r['speedup']:.2f}x | {r[f'{k}_updates_per_s']:.3g} | "
            f"{r[f'{k}_bytes_per_node']:.0f} | {r.get(f'{k}_sweeps_to_tol', '-')} | "
            f"{r.get(f'{k}_seconds_to_tol', float('nan')):.1f} ({r.get('gather_seconds_to_tol', float('nan')):.1f}) |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# Certified truth: decisiveness and speed of `certify`, failures and cost of the shield

def bench_certify(name: str, n: int, horizon="default", seed: int = 0) -> dict:
    """Certify ``n`` benchmark states (after one warm-up state, so compilation is not timed)."""
    from .certify import certify, sample_states
    from .systems import get_system

    system = get_system(name)
    states = sample_states(system, n, seed)
    certify(system, states[:1], horizon)  # compile, prove and cache what the strategy needs
    cert = certify(system, states, horizon)
    s = cert.summary()
    return {"system": name, "horizon": s["horizon"], "n": s["n"], "safe": s["safe"], "unsafe": s["unsafe"],
            "undecided": s["undecided"], "undecided_fraction": s["undecided_fraction"], "seconds": s["seconds"],
            "states_per_second": s["states_per_second"], "rejected_witnesses": cert.info["rejected_witnesses"]}


def bench_shield(name: str, episodes: int, seed: int = 0) -> dict:
    """``episodes`` shielded episodes of the system's environment under a uniformly random nominal policy."""
    import gymnasium as gym
    import numpy as np

    from .shield import SafetyShield
    from .systems import get_system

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

    from .learning import TrainConfig, train
    from .learning.config import RECIPES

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
