"""``hjverify bench --targets``: the speed targets' figures, side by side in one run.

* **certification** of the benchmark states (``sample_states(system, n, 0)``) of CartPole (H = 500 and inf), the
  kart and the double integrator, on the reference path (:func:`hjverify.certify.threads.reference_path`: one
  thread, Python plans and rollouts, the pole-grid abstraction run to its end) and on the default one, with
  whether the two certificates are identical (verdicts, refutation steps, witnesses, methods);
* a **default audit** (``hjverify audit`` of a checkpoint with default settings) by stage, saying whether its
  truths came from the cache (a first audit computes and caches them);
* the **sweep against the memory floor** on CartPole's 41⁴ and 51⁴ grids and the general gather on the kart and
  the double integrator against the JAX gather (:func:`hjverify.bench.bench_case`).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from ..cache import DiskCache
from ..certify import certify_states, sample_states
from ..certify.threads import reference_path
from ..evaluate.audit import AuditSettings, run_audit
from ..evaluate.critics import load_critic
from ..horizon import EPISODE, FOREVER
from ..progress import Stages
from ..solving.grid import Grid
from ..systems import get_system
from .sweeps import bench_case, bench_systems, device_bandwidth, format_table, machine, memory_bandwidth
from .training import bench_training, format_training

#: (system, horizon) of the certification benchmark
CERTIFY_SETS = (("cartpole", EPISODE), ("cartpole", FOREVER), ("kart", EPISODE), ("double-integrator", EPISODE))
#: targets the issue set, states per second on 2 cores
CERTIFY_TARGETS = {("cartpole", 500): 1000, ("cartpole", None): 500, ("kart", 300): 500}
#: the committed checkpoint whose default audit is timed (relative to a checkout of the project)
AUDIT_MODEL = Path(__file__).resolve().parents[2] / "reports" / "train" / "cartpole_annealed_seed0.safetensors"
#: the sweep grids of the target
SWEEP_GRIDS = (("cartpole", (41, 41, 41, 41)), ("cartpole", (51, 51, 51, 51)), ("kart", None),
               ("double-integrator", None))


def identical(a, b) -> bool:
    """Two certificates of the same states say the same: verdicts, refutation steps, witnesses, and the name of
    the method that decided each state."""
    names = [[c.methods[i] if i >= 0 else None for i in c.method] for c in (a, b)]
    return bool(np.array_equal(a.verdict, b.verdict) and np.array_equal(a.refuted_by, b.refuted_by)
                and np.array_equal(a.witness_actions, b.witness_actions) and names[0] == names[1])


def certify_before_after(n: int = 1500, seed: int = 0, sets=CERTIFY_SETS) -> list[dict]:
    """States per second of each benchmark set on the reference path and the default path (each after a warm-up
    on 64 other states, so compilation and one-time proofs are not timed)."""
    rows = []
    for name, horizon in sets:
        system = get_system(name)
        states = sample_states(system, n, seed)
        timed = {}
        for path in ("reference", "default"):
            with reference_path() if path == "reference" else contextlib.nullcontext():
                certify_states(system, sample_states(system, 64, seed + 1), horizon)
                t0 = time.perf_counter()
                timed[path] = (certify_states(system, states, horizon), time.perf_counter() - t0)
        (ref, t_ref), (new, t_new) = timed["reference"], timed["default"]
        h = None if new.horizon is FOREVER else int(new.horizon)
        rows.append({"system": name, "horizon": h, "n": n, **new.counts(), "reference_states_per_second": n / t_ref,
                     "states_per_second": n / t_new, "speedup": t_ref / t_new, "identical": identical(ref, new),
                     "target_states_per_second": CERTIFY_TARGETS.get((name, h))})
    return rows


def audit_by_stage(model: str | Path | None = None) -> dict:
    """A default audit of ``model`` (default: :data:`AUDIT_MODEL` where the checkout has it), timed by stage,
    with what it had to compute first (nothing: every truth was cached)."""
    import torch

    model = Path(model) if model is not None else AUDIT_MODEL
    if not model.exists():
        return {"model": str(model), "skipped": "the checkpoint is not here (run from a checkout of the project)"}
    torch.set_num_threads(1)  # what the audit command does
    computed: list[str] = []
    stages = Stages(False)
    with stages("load the critic"):
        critic = load_critic(str(model))
    run_audit(critic, AuditSettings(), cache=DiskCache(on_compute=lambda p: computed.append(str(p))), stages=stages)
    return {"model": str(model), "timing": stages.timing(), "computed_first": computed, "cached": not computed}


def sweep_against_floor(quick: bool = False) -> dict:
    """:func:`hjverify.bench.bench_case` on :data:`SWEEP_GRIDS` (their default grids for kart and double
    integrator), timing only."""
    bandwidth, device_bw = memory_bandwidth(), device_bandwidth()
    rows = []
    for name, shape in SWEEP_GRIDS[1:2] if quick else SWEEP_GRIDS:
        system = get_system(name)
        rows.append(bench_case(system, Grid.for_system(system, shape), solve_to_tol=False, bandwidth=bandwidth,
                               device_bw=device_bw))
    return {"machine": machine(), "gamma": 0.99, "tol": 1e-4, "dtype": "float32", "bandwidth_gb_s": bandwidth / 1e9,
            "device_bandwidth_gb_s": device_bw and device_bw / 1e9, "rows": rows}


def run_targets(n: int = 1500, model=None) -> dict:
    return {"certify": certify_before_after(n), "audit": audit_by_stage(model), "sweep": sweep_against_floor()}


def format_targets(res: dict) -> str:
    lines = ["## Certification (benchmark states, 2 paths in one run)", "",
             "| system | horizon | states | safe / unsafe / undecided | reference states/s | states/s | speed-up | "
             "target | identical |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["certify"]:
        lines.append(f"| {r['system']} | {'inf' if r['horizon'] is None else r['horizon']} | {r['n']} | "
                     f"{r['safe']} / {r['unsafe']} / {r['undecided']} | {r['reference_states_per_second']:.0f} | "
                     f"{r['states_per_second']:.0f} | {r['speedup']:.1f}x | {r['target_states_per_second'] or '-'} | "
                     f"{'yes' if r['identical'] else 'NO'} |")
    a = res["audit"]
    lines += ["", f"## Default audit of {a['model']}", ""]
    if "skipped" in a:
        lines.append(f"skipped: {a['skipped']}")
    else:
        lines += [f"truths {'all cached' if a['cached'] else 'computed first: ' + ', '.join(a['computed_first'])}", "",
                  "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in a["timing"].items()]
    lines += ["", "## Sweep against the memory floor", "", format_table(res["sweep"])]
    return "\n".join(lines)




def run_gpu(certify_states_n: int = 1500, train_episodes: int = 20) -> dict:
    """``hjverify bench --gpu``: on the machine's JAX device (a GPU where JAX sees one; it says which), the JAX
    kernels against the compiled CPU kernel and the JAX gather on every system's benchmark grids (solved to the
    tolerance on the first grid of each), the certification of the benchmark states, and the trainers side by
    side. About 5–10 minutes."""
    import jax

    device = jax.devices()[0]
    bandwidth, device_bw = memory_bandwidth(), device_bandwidth()
    sweep = []
    for name in bench_systems():
        system = get_system(name)
        for k, shape in enumerate(system.bench_grids):
            sweep.append(bench_case(system, Grid.for_system(system, shape), solve_to_tol=k == 0, bandwidth=bandwidth,
                                    device_bw=device_bw))
    return {"machine": machine(), "gpu": device.platform == "gpu",
            "device": f"{device.platform}: {getattr(device, 'device_kind', str(device))}",
            "sweep": {"machine": machine(), "gamma": 0.99, "tol": 1e-4, "dtype": "float32",
                      "bandwidth_gb_s": bandwidth / 1e9, "device_bandwidth_gb_s": device_bw and device_bw / 1e9,
                      "rows": sweep},
            "certify": certify_before_after(certify_states_n),
            "training": bench_training("cartpole", train_episodes, seeds=10, workers=min(10, os.cpu_count() or 1))}


def format_gpu(res: dict) -> str:
    head = (f"device: {res['device']}" + ("" if res["gpu"] else " (no GPU visible to JAX: every JAX row ran on the "
                                           "CPU)"))
    cert = format_targets({"certify": res["certify"], "audit": {"model": "-", "skipped": "not part of --gpu"},
                           "sweep": res["sweep"]}).split("\n## Default audit")[0]
    return "\n".join([head, "", "## Sweeps", "", format_table(res["sweep"]), "", cert, "", "## Training", "",
                      format_training({"training": [res["training"]]})])


__all__ = ["AUDIT_MODEL", "CERTIFY_SETS", "audit_by_stage", "certify_before_after", "format_gpu", "format_targets",
           "identical", "run_gpu", "run_targets", "sweep_against_floor"]
