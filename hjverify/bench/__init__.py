"""``hjverify bench``: what hjverify's speed is, measured side by side in one run.

By default the sweep benchmark (:mod:`.sweeps`): per grid, the compiled CPU kernel (``cpu-separable`` /
``cpu-gather``), the JAX kernel (``separable`` / ``fused``) and the straightforward JAX gather, with updates per
second and the **memory floor** (the time one sweep would take if it only streamed the value array in and out at
the bandwidth measured in the same run). Instead, with a flag: certification, viability kernels, the shield and
the trainers (:mod:`.certified`), the speed targets' figures in one run (``--targets``, :mod:`.targets`), the
device table (``--gpu``), or the command line's start-up time. On a machine where JAX sees a GPU the JAX rows run
there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..horizon import EPISODE, FOREVER
from ..options import setting
from ..systems import get_system, system_class, trainable
from .certified import bench_cells, bench_certify, bench_shield, format_certified
from .sweeps import bench_case, bench_systems, format_table, machine, memory_bandwidth, run_bench
from .targets import format_gpu, format_targets, run_gpu, run_targets
from .training import bench_training, format_training


@dataclass(frozen=True)
class BenchSettings:
    """What ``hjverify bench`` measures: the sweep kernels by default, or one of the other benchmarks."""

    quick: bool = setting(False, "smallest grid of each system, timing only")
    certify: int = setting(0, "instead: certify N benchmark states per system (episode horizon and inf)",
                           metavar="N")
    train: int = setting(0, "instead: training speed, the compiled (JAX) trainer against the numpy reference, "
                         "side by side (recipe paper; --seeds seeds each)", metavar="EPISODES")
    seeds: int = setting(2, "seeds per trainer for --train")
    shield: int = setting(0, "instead: run the shield for EPISODES episodes with a random nominal policy",
                          metavar="EPISODES")
    cells: bool = setting(False, "instead: build each system's inner and outer viability kernels from scratch, "
                          "timed")
    gpu: bool = setting(False, "instead: the device table (JAX kernels on every benchmark grid, certification, "
                        "the trainers), on the GPU JAX sees, else on the CPU, saying which; about 5-10 minutes")
    targets: int = setting(0, "instead: the speed targets' figures in one run: certification of N benchmark states "
                           "per set on the reference and the default path, a default audit by stage, the sweep "
                           "against the memory floor", metavar="N")
    startup: int = setting(0, "instead: time N runs each of `hjverify --help` and a usage error in fresh processes",
                           metavar="N")


# ---------------------------------------------------------------------------------------------------------
# One entry point and the tables it prints


def run(systems: list[str], settings: BenchSettings, progress=None) -> dict:
    """The benchmark ``settings`` selects, on ``systems`` (default: every system with benchmark grids, or the
    systems each other benchmark applies to)."""
    systems = [system_class(n).name for n in systems]  # module:Class references register their system
    sweeps = not (settings.gpu or settings.targets or settings.startup or settings.train or settings.certify
                  or settings.shield or settings.cells)
    for name in systems if sweeps else []:  # the other benchmarks run on any system
        if name not in bench_systems():
            raise InputError(f"no benchmark grids for {name!r}; choose from {', '.join(bench_systems())}",
                             param="systems")
    if settings.gpu:
        return run_gpu()
    if settings.targets:
        return {"machine": machine(), **run_targets(settings.targets)}
    if settings.startup:
        return {"machine": machine(), "startup": bench_startup(settings.startup)}
    if settings.train:
        names = systems or [n for n in bench_systems() if n in trainable()][:1]  # the first: training is slow
        return {"machine": machine(), "training": [bench_training(n, settings.train, settings.seeds) for n in names]}
    if settings.certify or settings.shield or settings.cells:
        return _certified(systems or bench_systems(), settings)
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
    if "gpu" in res:
        return format_gpu(res)
    if "startup" in res:
        return "\n".join(["| command | runs | median s | max s |", "|---|---|---|---|"]
                         + [f"| `{r['command']}` | {r['runs']} | {r['median_s']:.2f} | {r['max_s']:.2f} |"
                            for r in res["startup"]])
    if "training" in res:
        return format_training(res)
    if "sweep" in res:
        return format_targets(res)
    if "rows" in res:
        m = res["machine"]
        dev = res.get("device_bandwidth_gb_s")
        head = (f"machine: {m['cpus']} CPUs ({m['numba_threads']} threads for the compiled kernels), "
                f"{m['processor']}, {m['platform']}, jax {m['jax']} on {m['device']}; memory floor at "
                f"{res['bandwidth_gb_s']:.1f} GB/s (host)" + (f", {dev:.0f} GB/s (device)" if dev else ""))
        return head + "\n" + format_table(res)
    return format_certified(res)


__all__ = ["BenchSettings", "bench_case", "bench_cells", "bench_certify", "bench_shield", "bench_training",
           "format_result", "machine", "memory_bandwidth", "run", "run_bench"]
