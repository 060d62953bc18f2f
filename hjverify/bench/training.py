"""``hjverify bench --train``: the compiled trainer against the reference, side by side in one run.

The reference is the numpy trainer (:mod:`hjverify.learning.train`, the torch updates' numpy twin) with its seeds
in two worker processes, as ``hjverify experiment`` runs them by default; the compiled trainer
(:mod:`hjverify.learning.jax_train`) runs the same seeds in one program. Both use recipe ``paper`` (5 gradient
updates per environment step). Reported per trainer: environment steps per second per seed and in aggregate
(all seeds' steps over the wall time they took together, the compiler's first call included), and what each seed
learned (mean return, failures), with the seeds' mean and 95 % bootstrap interval — the two trainers should agree
in distribution, not bit for bit.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from ..stats import bootstrap_ci


def _reference_run(args) -> dict:
    """One reference run in a worker process (its entry point: one torch thread)."""
    name, cfg_dict = args
    import torch

    from ..agent.config import TrainConfig
    from ..learning.train import train

    torch.set_num_threads(1)
    res = train(name, TrainConfig(**{**cfg_dict, "hidden": tuple(cfg_dict["hidden"])}))
    return _row(res)


def _row(res) -> dict:
    s = res.summary()
    return {"seed": s["seed"], "env_steps": s["env_steps"], "seconds": s["seconds"], "mean_return": s["mean_return"],
            "failures": s["failures"], "returns": s["returns"], "gradient_updates": s["gradient_updates"]}


def bench_training(name: str, episodes: int, seeds: int = 2, workers: int = 2, mapping: str | None = None) -> dict:
    """Both trainers on ``seeds`` seeds of ``episodes`` episodes (recipe ``paper``) on system ``name``."""
    import torch

    from ..agent.config import RECIPES, TrainConfig
    from ..learning.jax_train import default_mapping, train_seeds

    torch.set_num_threads(1)
    cfgs = [TrainConfig(**RECIPES["paper"], episodes=episodes, seed=s) for s in range(seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=min(workers, seeds), mp_context=get_context("spawn")) as ex:
        ref = list(ex.map(_reference_run, [(name, c.describe()) for c in cfgs]))
    ref_wall = time.perf_counter() - t0
    busy = _busiest_worker(ref, min(workers, seeds))
    mapping = mapping or default_mapping()
    t0 = time.perf_counter()
    runs = train_seeds(name, [TrainConfig(**{**c.describe(), "hidden": c.hidden, "updates": "jax"}) for c in cfgs],
                       mapping=mapping)
    jax_wall = time.perf_counter() - t0
    rows = {"numpy": ref, "jax": [_row(r) for r in runs]}
    out = {"system": name, "episodes": episodes, "seeds": seeds, "workers": min(workers, seeds), "mapping": mapping,
           "device": _device(), "rows": rows, "wall_seconds": {"numpy": ref_wall, "jax": jax_wall}}
    # aggregate: all steps over the time the seeds took together (the reference: its busiest worker's training)
    out["aggregate_steps_per_second"] = {"numpy": sum(r["env_steps"] for r in ref) / busy,
                                         "jax": sum(r["env_steps"] for r in rows["jax"]) / runs[0].seconds}
    out["per_seed_steps_per_second"] = {k: [r["env_steps"] / r["seconds"] for r in v] for k, v in rows.items()}
    out["speedup"] = out["aggregate_steps_per_second"]["jax"] / out["aggregate_steps_per_second"]["numpy"]
    rng = np.random.default_rng(0)
    out["learned"] = {k: {m: [float(x) for x in bootstrap_ci(np.array([r[m] for r in v], float), rng)]
                          for m in ("mean_return", "failures")} for k, v in rows.items()}
    return out


def _busiest_worker(rows: list[dict], workers: int) -> float:
    """The training seconds of the busiest worker when the runs are dealt out in order (as ``map`` does)."""
    loads = [0.0] * workers
    for r in rows:
        loads[loads.index(min(loads))] += r["seconds"]
    return max(loads)


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', d.platform)}"


def format_training(res: dict) -> str:
    lines = ["| system | episodes x seeds | trainer | env steps/s, aggregate | per seed | speed-up | mean return "
             "per seed [mean, 95 % interval] | failures per seed |", "|---|---|---|---|---|---|---|---|"]
    for t in res["training"]:
        for k, label in (("numpy", f"reference (numpy, {t['workers']} processes)"),
                         ("jax", f"compiled (JAX {t['mapping']}, one program, {t['device']})")):
            rows, learned = t["rows"][k], t["learned"][k]
            per_seed = ", ".join(f"{x:.0f}" for x in t["per_seed_steps_per_second"][k])
            m, lo, hi = learned["mean_return"]
            returns = ", ".join(f"{r['mean_return']:.1f}" for r in rows) + f" [{m:.1f}, {lo:.1f}–{hi:.1f}]"
            failures = ", ".join(str(r["failures"]) for r in rows)
            speedup = t["speedup"] if k == "jax" else 1.0
            lines.append(f"| {t['system']} | {t['episodes']} x {t['seeds']} | {label} | "
                         f"{t['aggregate_steps_per_second'][k]:.0f} | {per_seed} | {speedup:.2f}x | {returns} | "
                         f"{failures} |")
    return "\n".join(lines)
