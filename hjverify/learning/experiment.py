"""Baseline SAC against SAC with the least-restrictive filter over several seeds, with bootstrap intervals."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .config import TrainConfig


def _run_one(args):
    """One training run in a worker process (its entry point: it sets the process's torch threads)."""
    import torch

    from .train import train

    system_name, cfg_dict = args
    cfg_dict = dict(cfg_dict)
    cfg_dict["hidden"] = tuple(cfg_dict["hidden"])
    torch.set_num_threads(int(cfg_dict["torch_threads"]))
    res = train(system_name, TrainConfig(**cfg_dict))
    return {"config": res.config.describe(), "log": res.log, "summary": res.summary()}


def bootstrap_ci(samples: np.ndarray, rng: np.random.Generator, n_boot: int = 2000, level: float = 0.95):
    """Percentile bootstrap interval of the mean over axis 0 (seeds); works column-wise for 2-D input."""
    x = np.asarray(samples, dtype=np.float64)
    k = x.shape[0]
    idx = rng.integers(0, k, size=(n_boot, k))
    means = x[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return x.mean(axis=0), lo, hi


def run_experiment(system_name: str, seeds: int, episodes: int, workers: int = 2, base: TrainConfig | None = None,
                   progress=None) -> dict:
    base = base or TrainConfig()
    jobs = []
    for f in ("none", "lrsf"):
        for s in range(seeds):
            jobs.append((system_name, replace(base, filter=f, seed=s, episodes=episodes).describe()))
    results = []
    if workers <= 1:
        for j in jobs:
            results.append(_run_one(j))
            if progress:
                progress(len(results), len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            for r in ex.map(_run_one, jobs):
                results.append(r)
                if progress:
                    progress(len(results), len(jobs))
    return {"system": system_name, "seeds": seeds, "episodes": episodes, "runs": results}


def analyse(exp: dict, first: int = 10, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {"system": exp["system"], "seeds": exp["seeds"], "episodes": exp["episodes"], "agents": {}}
    for f in ("none", "lrsf"):
        runs = [r for r in exp["runs"] if r["config"]["filter"] == f]
        ret = np.array([[e["return"] for e in r["log"]] for r in runs])
        shield = np.array([[e["shield_rate"] for e in r["log"]] for r in runs])
        fails = np.array([sum(e["failed"] for e in r["log"]) for r in runs], dtype=float)
        first_fails = np.array([sum(e["failed"] for e in r["log"][:first]) for r in runs], dtype=float)
        m, lo, hi = bootstrap_ci(ret, rng)
        sm, slo, shi = bootstrap_ci(shield, rng)
        agent = {
            "return_mean": m.tolist(), "return_lo": lo.tolist(), "return_hi": hi.tolist(),
            "shield_mean": sm.tolist(), "shield_lo": slo.tolist(), "shield_hi": shi.tolist(),
        }
        for name, arr in (
            (f"return_first{first}", ret[:, :first].mean(1)),
            ("return_all", ret.mean(1)),
            (f"return_last{first}", ret[:, -first:].mean(1)),
            ("failures", fails),
            (f"failures_first{first}", first_fails),
            ("env_steps", np.array([r["summary"]["env_steps"] for r in runs], float)),
            ("steps_per_second", np.array([r["summary"]["steps_per_second"] for r in runs], float)),
        ):
            mm, l, h = bootstrap_ci(arr, rng)
            agent[name] = {"mean": float(mm), "lo": float(l), "hi": float(h), "per_seed": arr.tolist()}
        out["agents"][f] = agent
    return out


def write_report(analysis: dict, out_dir: str | Path, command: str) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from .._json import dumps
    from ..safeio import atomic_path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(14, 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    labels = {"none": "SAC (no filter)", "lrsf": "SAC + least-restrictive filter"}
    colors = {"none": "tab:gray", "lrsf": "tab:blue"}
    for f, a in analysis["agents"].items():
        ep = np.arange(1, len(a["return_mean"]) + 1)
        axes[0].plot(ep, a["return_mean"], color=colors[f], label=labels[f])
        axes[0].fill_between(ep, a["return_lo"], a["return_hi"], color=colors[f], alpha=0.25)
        axes[1].plot(ep, a["shield_mean"], color=colors[f], label=labels[f])
        axes[1].fill_between(ep, a["shield_lo"], a["shield_hi"], color=colors[f], alpha=0.25)
    axes[0].set(xlabel="episode", ylabel="return", title="Return (mean over seeds, 95% bootstrap band)")
    axes[1].set(xlabel="episode", ylabel="overrides / step", title="Shield rate")
    names = list(analysis["agents"])
    vals = [analysis["agents"][f]["failures"] for f in names]
    axes[2].bar(range(len(names)), [v["mean"] for v in vals], color=[colors[f] for f in names],
                yerr=[[v["mean"] - v["lo"] for v in vals], [v["hi"] - v["mean"] for v in vals]], capsize=6)
    axes[2].set_xticks(range(len(names)), [labels[f] for f in names], fontsize=8)
    axes[2].set(ylabel="failures during training", title="Failures per seed (95% bootstrap CI)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{analysis['system']}: {analysis['seeds']} seeds x {analysis['episodes']} episodes", fontsize=10)
    fig.tight_layout()
    fig_path = out_dir / "experiment.png"
    with atomic_path(fig_path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")

    rows = ["| metric (mean over seeds, 95% bootstrap CI) | " + " | ".join(labels[f] for f in names) + " |",
            "|---|" + "---|" * len(names)]
    keys = [k for k in analysis["agents"]["none"] if isinstance(analysis["agents"]["none"][k], dict)
            and "mean" in analysis["agents"]["none"][k]]
    for k in keys:
        cells = []
        for f in names:
            v = analysis["agents"][f][k]
            cells.append(f"{v['mean']:.1f} [{v['lo']:.1f}, {v['hi']:.1f}]")
        rows.append(f"| {k} | " + " | ".join(cells) + " |")
    md = (f"# Experiment: {analysis['system']}\n\nCommand: `{command}`\n\n![experiment](experiment.png)\n\n"
          + "\n".join(rows) + "\n")
    md_path = out_dir / "experiment.md"
    with atomic_path(md_path) as tmp:
        tmp.write_text(md)
    js_path = out_dir / "experiment.json"
    with atomic_path(js_path) as tmp:
        tmp.write_text(dumps(analysis))
    return [fig_path, md_path, js_path]


__all__ = ["analyse", "bootstrap_ci", "run_experiment", "write_report"]
