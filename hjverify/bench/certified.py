"""Benchmarks of certified truth: certification, viability kernels, the shield."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from ..certify import certify_states, sample_states
from ..certify.viability import Cells, cell_images, viability_kernel
from ..evaluate.shield import SafetyShield
from ..horizon import EPISODE
from ..solving.grid import Grid
from ..systems import get_system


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


__all__ = ["bench_cells", "bench_certify", "bench_shield", "format_certified"]
