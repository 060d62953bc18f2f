"""``hjverify experiment``: does a learned safety filter hold? Four configurations over seeds, with intervals.

Configurations (each trained with the same SAC, seeds 0…k−1):

* ``sac`` — plain SAC, no filter (its safety critic learns alongside, unused);
* ``paper`` — the seed paper's least-restrictive filter: γ = 0.99, threshold 0;
* ``annealed`` — γ annealed 0.9 → 0.999 and the threshold chosen after training from a held-out certified sample
  (:data:`hjverify.learning.config.RECIPES`);
* ``shield`` — SAC behind the certified shield (zero failures by construction: the upper bound).

Per run: return and failures during training, and after training the critic's certified false-safe interval on
the evaluation sample (certified states inside the constraints, seed 0, not used in training) at the deployed
threshold, and closed-loop failure rates under a uniformly random nominal policy from the environment's reset
distribution and from certified-safe starts: behind the run's own filter (``paper``, ``annealed``), behind
nothing (``sac``: the random policy itself) or behind the shield (``shield``). Beside them, the exact grid
``Q_γ`` at the annealed critic's final γ behind the same thresholds, from the same starts. Means over seeds with
95 % percentile-bootstrap intervals.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

from .._json import dumps
from ..agent.config import TrainConfig
from ..cache import DiskCache
from ..cluster import connect, run_jobs
from ..evaluate.critics import agent_critic, grid_critic
from ..evaluate.metrics import certified_rates
from ..evaluate.report import code_span, escape
from ..evaluate.rollouts import run_filtered, run_shield, start_states
from ..plotting import new_figure, save_png
from ..safeio import atomic_path
from ..solving import SolverSettings
from ..solving.grid import Grid
from ..stats import bootstrap_ci
from ..systems import get_system
from .jax_train import train_seeds
from .settings import COLORS, CONFIGS, LABELS, SHIELD_ROLLOUTS, ExperimentSettings
from .threshold import training_certificates
from .train import train


def evaluate(system, agent, threshold: float, kind: str, cert, rollouts: int, seed: int) -> dict:
    """After training: certified rates at ``threshold`` and the closed loop under a random nominal policy."""
    critic = agent_critic(agent, system, threshold)
    rates = certified_rates(critic(cert.states).max(axis=1) > threshold, cert)
    out = {"false_safe": rates["false_safe_rate"], "false_unsafe": rates["false_unsafe_rate"],
           "threshold": float(threshold), "closed_loop": {}, "override_rate": {}}
    horizon = system.episode_steps
    for s_i, starts_name in enumerate(("reset", "certified safe")):
        starts = start_states(starts_name, system, critic, cert, rollouts, np.random.default_rng(seed + 7919 * s_i),
                              seed)
        run_seed = seed + 1000 * s_i
        if kind == "shield":  # the shield's closed loop does not depend on the run; fewer episodes suffice
            starts = starts[: min(len(starts), SHIELD_ROLLOUTS)]
            failed, _, over, total = run_shield(system, starts, "uniform random", critic, run_seed, horizon)
        else:
            # no filter (SAC, the soft-penalty actor): -inf, the filter never overrides
            thr = -np.inf if CONFIGS.get(kind, {}).get("filter") == "none" else threshold
            failed, _, over, total = run_filtered(system, critic, thr, starts, "uniform random", critic, run_seed,
                                                  horizon)
        out["closed_loop"][starts_name] = float(np.mean(failed))
        out["override_rate"][starts_name] = over / max(total, 1)
    return out


def _run_one(args):
    """One training run and its evaluation, in a worker process (its entry point: it sets torch's threads)."""
    system_name, name, cfg_dict, rollouts, eval_samples = args
    cfg_dict = dict(cfg_dict)
    cfg_dict["hidden"] = tuple(cfg_dict["hidden"])
    cfg = TrainConfig(**cfg_dict)
    torch.set_num_threads(int(cfg.torch_threads))
    system = get_system(system_name)
    res = train(system, cfg, certificates=training_certificates(system, cfg))
    cert = DiskCache().certified_sample(system, eval_samples, 0)
    ev = evaluate(system, res.agent, res.threshold, name, cert, rollouts, 10_000 + cfg.seed)
    return {"name": name, "config": cfg.describe(), "log": res.log, "summary": res.summary(), "evaluation": ev}


def _run_config(args):
    """Every seed of one configuration trained together by the compiled trainer, then each evaluated (a worker's
    entry point, like :func:`_run_one`)."""
    system_name, name, cfg_dicts, rollouts, eval_samples = args
    cfgs = [TrainConfig(**{**d, "hidden": tuple(d["hidden"]), "updates": "jax"}) for d in cfg_dicts]
    torch.set_num_threads(int(cfgs[0].torch_threads))
    system = get_system(system_name)
    runs = train_seeds(system, cfgs, certificates=training_certificates(system, cfgs[0]))
    cert = DiskCache().certified_sample(system, eval_samples, 0)
    out = []
    for cfg, res in zip(cfgs, runs):
        ev = evaluate(system, res.agent, res.threshold, name, cert, rollouts, 10_000 + cfg.seed)
        out.append({"name": name, "config": cfg.describe(), "log": res.log, "summary": res.summary(),
                    "evaluation": ev})
    return out


def _grid_baseline(system, runs: list[dict], rollouts: int, eval_samples: int) -> dict | None:
    """The exact grid ``Q_γ`` (γ: the annealed critic's final value) behind each annealed run's threshold, from
    that run's starts: what a perfect critic of the same equation does behind the same filter."""
    ann = [r for r in runs if r["name"] == "annealed"]
    if not ann:
        return None
    gamma = ann[0]["summary"]["gamma_safety_final"]
    cache = DiskCache()
    sol = cache.solution(system, Grid.for_system(system), SolverSettings(gamma=gamma))
    crit = grid_critic(sol)
    cert = cache.certified_sample(system, eval_samples, 0)
    out = {"gamma": gamma, "solution": sol.provenance(), "reset": [], "certified safe": []}
    for r in ann:
        seed, thr = 10_000 + r["config"]["seed"], r["evaluation"]["threshold"]
        crit.threshold = thr
        for s_i, starts_name in enumerate(("reset", "certified safe")):
            starts = start_states(starts_name, system, crit, cert, rollouts,
                                  np.random.default_rng(seed + 7919 * s_i), seed)
            failed = run_filtered(system, crit, thr, starts, "uniform random", crit, seed + 1000 * s_i,
                                  system.episode_steps)[0]
            out[starts_name].append(float(np.mean(failed)))
    return out


def _run_jobs(jobs: list, workers: int, progress, cluster: str | None = None, fn=_run_one) -> list:
    """Every job's result, in order: on a Dask cluster (``cluster``), in ``workers`` processes, or here."""
    if cluster is not None:
        with connect(cluster) as client:
            return run_jobs(fn, jobs, client, progress)
    if workers <= 1:
        return run_jobs(fn, jobs, None, progress)
    results = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
        for r in ex.map(fn, jobs):
            results.append(r)
            if progress:
                progress(len(results), len(jobs))
    return results


def run_experiment(system_name: str, settings: ExperimentSettings | None = None, *, progress=None) -> dict:
    """Train and evaluate every configuration of ``settings`` for its seeds (in ``settings.workers`` processes)."""
    settings, base = (settings or ExperimentSettings()).resolved()
    system = get_system(system_name)
    jobs, grouped = [], []
    for name in settings.configs:
        cfgs = [replace(base, **CONFIGS[name], seed=s, episodes=settings.episodes) for s in range(settings.seeds)]
        # workers import the system by its reference: one registered in this process only is found there too
        jobs += [(system.reference(), name, c.describe(), settings.rollouts, settings.eval_samples) for c in cfgs]
        grouped.append((system.reference(), name, [c.describe() for c in cfgs], settings.rollouts,
                        settings.eval_samples))
    # the certified samples, once, before the workers start (they read them from the cache)
    DiskCache().certified_sample(system, settings.eval_samples, 0)
    for name in settings.configs:
        training_certificates(system, replace(base, **CONFIGS[name]))
    if settings.trainer == "jax":  # a configuration's seeds in one compiled program
        results = [r for rs in _run_jobs(grouped, settings.workers, progress, settings.cluster, _run_config)
                   for r in rs]
    else:
        results = _run_jobs(jobs, settings.workers, progress, settings.cluster)
    grid = None if settings.no_grid_baseline else _grid_baseline(system, results, settings.rollouts,
                                                                   settings.eval_samples)
    return {"system": system.name, "seeds": settings.seeds, "episodes": settings.episodes,
            "rollouts": settings.rollouts, "eval_samples": settings.eval_samples,
            "configs": list(settings.configs), "runs": results, "grid_baseline": grid}


METRICS = (
    ("return_all", "mean return over training"),
    ("return_last10", "mean return, last 10 episodes"),
    ("failures_per_100", "failures during training per 100 episodes"),
    ("false_safe_lower", "certified false-safe rate, lower (%)"),
    ("false_safe_upper", "certified false-safe rate, upper (%)"),
    ("cl_reset", "closed loop, random nominal, failures from reset (%)"),
    ("cl_certified", "closed loop, random nominal, failures from certified-safe starts (%)"),
    ("override_reset", "closed loop from reset: share of steps overridden (%)"),
    ("threshold", "deployed threshold"),
    ("steps_per_second", "environment steps per second"),
)


def analyse(exp: dict, seed: int = 0) -> dict:
    """Means over seeds with 95 % bootstrap intervals of every metric of every configuration."""
    rng = np.random.default_rng(seed)
    out = {k: exp[k] for k in ("system", "seeds", "episodes", "rollouts", "configs", "eval_samples")}
    out["episode_steps"] = get_system(exp["system"]).episode_steps
    out["agents"] = {}
    for name in exp["configs"]:
        runs = [r for r in exp["runs"] if r["name"] == name]
        ret = np.array([[e["return"] for e in r["log"]] for r in runs])
        ev = [r["evaluation"] for r in runs]
        per_seed = {
            "return_all": ret.mean(1),
            "return_last10": ret[:, -10:].mean(1),
            "failures_per_100": np.array([100 * np.mean([e["failed"] for e in r["log"]]) for r in runs]),
            "false_safe_lower": np.array([100 * e["false_safe"]["lower"] for e in ev]),
            "false_safe_upper": np.array([100 * e["false_safe"]["upper"] for e in ev]),
            "cl_reset": np.array([100 * e["closed_loop"]["reset"] for e in ev]),
            "cl_certified": np.array([100 * e["closed_loop"]["certified safe"] for e in ev]),
            "threshold": np.array([e["threshold"] for e in ev]),
            "override_reset": np.array([100 * e["override_rate"]["reset"] for e in ev]),
            "steps_per_second": np.array([r["summary"]["steps_per_second"] for r in runs]),
        }
        m, lo, hi = bootstrap_ci(ret, rng)
        agent = {"return_mean": m.tolist(), "return_lo": lo.tolist(), "return_hi": hi.tolist()}
        for k, arr in per_seed.items():
            mm, lo_, hi_ = bootstrap_ci(arr, rng)
            agent[k] = {"mean": float(mm), "lo": float(lo_), "hi": float(hi_), "per_seed": arr.tolist()}
        mon = [r["summary"]["monitor"] for r in runs if r["summary"]["monitor"]]
        if mon:
            eps = [m_["episode"] + 1 for m_ in mon[0]]
            up = np.array([[m_["false_safe"]["upper"] * 100 for m_ in ms] for ms in mon])
            lw = np.array([[m_["false_safe"]["lower"] * 100 for m_ in ms] for ms in mon])
            agent["monitor"] = {"episodes": eps, "false_safe_upper": bootstrap_ci(up, rng)[0].tolist(),
                                "false_safe_lower": bootstrap_ci(lw, rng)[0].tolist()}
        out["agents"][name] = agent
    gb = exp.get("grid_baseline")
    if gb:
        out["grid_baseline"] = {"gamma": gb["gamma"], "solution": gb["solution"]}
        for k, key in (("reset", "cl_reset"), ("certified safe", "cl_certified")):
            mm, lo_, hi_ = bootstrap_ci(100 * np.array(gb[k]), rng)
            out["grid_baseline"][key] = {"mean": float(mm), "lo": float(lo_), "hi": float(hi_),
                                         "per_seed": (100 * np.array(gb[k])).tolist()}
    return out


def _figure(analysis: dict, path: Path) -> Path:
    """Return over training, the monitor's certified false-safe rate, training failures and closed-loop failures,
    in a 2 × 2 layout; configurations whose return curves coincide are drawn once, labelled together. The values
    drawn are stored in the PNG (:func:`hjverify.plotting.figure_data`)."""
    from matplotlib.lines import Line2D

    agents = analysis["agents"]
    names = list(agents)
    fig = new_figure((12, 8))
    axes = fig.subplots(2, 2).ravel()
    data: dict = {"return": {}, "monitor": {}, "bars": {}}
    drawn: list = []  # (curve, [labels], config) of the return curves drawn
    for f, a in agents.items():
        curve = np.asarray(a["return_mean"], float)
        same = next((d for d in drawn if d[0].shape == curve.shape and np.array_equal(d[0], curve)), None)
        if same is not None:
            same[1].append(LABELS[f])
            data["return"][f] = {"same_as": same[2]}
            continue
        drawn.append((curve, [LABELS[f]], f))
        ep = np.arange(1, len(curve) + 1)
        axes[0].plot(ep, curve, color=COLORS[f], lw=1.4)
        axes[0].fill_between(ep, a["return_lo"], a["return_hi"], color=COLORS[f], alpha=0.15)
        data["return"][f] = {"mean": curve.tolist()}
    _monitor_curves(axes[1], agents, data)
    axes[0].legend(handles=[Line2D([], [], color=COLORS[f], label=_together(labs)) for _, labs, f in drawn],
                   fontsize=7)
    axes[0].set(xlabel="episode", ylabel="return")
    axes[0].set_title("Return (mean over seeds, 95 % bootstrap band)", fontsize=9)
    top = max((max(v["upper"] + v["lower"]) for v in data["monitor"].values()), default=0.0)
    axes[1].set_ylim(0, 100 if top > 50 else max(1.0, 1.1 * top))  # a rate: never drawn above 100 %
    axes[1].set(xlabel="episode", ylabel="%")
    axes[1].set_title("Certified false-safe rate during training (monitor)", fontsize=9)
    if data["monitor"]:
        axes[1].legend(fontsize=7)
    else:
        axes[1].text(0.5, 0.5, "no monitor points in these runs\n(the monitor runs every monitor_every episodes)",
                     ha="center", va="center", transform=axes[1].transAxes, fontsize=8)
    x = np.arange(len(names))
    for ax, key, title in ((axes[2], "failures_per_100", "Failures per 100 training episodes"),
                           (axes[3], "cl_reset", "Closed loop, random nominal: failures from reset (%)")):
        vals = [agents[f][key] for f in names]
        ax.bar(x, [v["mean"] for v in vals], color=[COLORS[f] for f in names],
               yerr=[[v["mean"] - v["lo"] for v in vals], [v["hi"] - v["mean"] for v in vals]], capsize=5)
        ax.set_xticks(x, names, fontsize=8)
        ax.set_title(title, fontsize=9)
        if key == "cl_reset":
            ax.set_ylim(0, min(100.0, max(1.0, 1.15 * max(v["hi"] for v in vals))))
        data["bars"][key] = {f: v["mean"] for f, v in zip(names, vals)}
    fig.suptitle(f"{analysis['system']}: {analysis['seeds']} seeds x {analysis['episodes']} episodes per "
                 "configuration", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, data)


def _monitor_curves(ax, agents: dict, data: dict) -> None:
    """Every configuration's monitor curve (whether or not its return curve coincides with another's); curves
    that coincide are drawn once, their labels stacked."""
    drawn: list = []
    for f, a in agents.items():
        if "monitor" not in a:
            continue
        mon = a["monitor"]
        key = (tuple(mon["episodes"]), tuple(mon["false_safe_upper"]), tuple(mon["false_safe_lower"]))
        same = next((d for d in drawn if d[0] == key), None)
        if same is not None:
            same[1].append(LABELS[f])
        else:
            drawn.append((key, [LABELS[f]], f))
        data["monitor"][f] = {"upper": list(mon["false_safe_upper"]), "lower": list(mon["false_safe_lower"])}
    for (eps, up, lo), labs, f in drawn:
        ax.plot(eps, up, "o-", color=COLORS[f], label=_together(labs) + ": upper")
        ax.plot(eps, lo, "o--", color=COLORS[f], label="lower")


def _together(labels: list[str]) -> str:
    """The labels of configurations drawn as one curve, one per line (so a legend stays inside its axes)."""
    return "\n= ".join(labels)


def _cell(v, digits=1) -> str:
    return f"{v['mean']:.{digits}f} [{v['lo']:.{digits}f}, {v['hi']:.{digits}f}]"


def _markdown(analysis: dict, command: str) -> str:
    agents = analysis["agents"]
    names = list(agents)
    rows = ["| metric (mean over seeds, 95% bootstrap CI) | " + " | ".join(LABELS[f] for f in names) + " |",
            "|---|" + "---|" * len(names)]
    for key, label in METRICS:
        digits = 4 if key == "threshold" else 1
        rows.append(f"| {label} | " + " | ".join(_cell(agents[f][key], digits) for f in names) + " |")
    gb = analysis.get("grid_baseline")
    extra = []
    if gb:
        extra = ["", f"Exact grid critic Q_γ (γ = {gb['gamma']:g}, {escape(str(gb['solution'].get('grid_shape')))})"
                 " behind each annealed run's threshold, from the same starts: failures from reset "
                 f"{_cell(gb['cl_reset'])} %, from certified-safe starts {_cell(gb['cl_certified'])} %."]
    return (f"# Experiment: {escape(analysis['system'])}\n\nCommand: {code_span(command)}\n\n"
            f"Closed-loop rows: {analysis['rollouts']} episodes of {analysis.get('episode_steps', '?')} steps"
            " per start kind and seed, uniformly random nominal policy. Certified rates on "
            f"{analysis['eval_samples']} certified states inside the constraints (seed 0, never used in training)."
            "\n\n"
            "![experiment](experiment.png)\n\n" + "\n".join(rows) + "\n" + "\n".join(extra) + "\n"
            + "".join(f"\n{n}\n" for n in analysis.get("notes", [])))  # notes: the caller's own text


def write_report(analysis: dict, out_dir: str | Path, command: str) -> list[Path]:
    """``experiment.png``, ``experiment.md`` and ``experiment.json`` under ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    fig_path = _figure(analysis, out_dir / "experiment.png")
    md_path = out_dir / "experiment.md"
    with atomic_path(md_path) as tmp:
        tmp.write_text(_markdown(analysis, command))
    js_path = out_dir / "experiment.json"
    with atomic_path(js_path) as tmp:
        tmp.write_text(dumps(analysis))
    return [fig_path, md_path, js_path]


def summary(analysis: dict, paths: list[Path]) -> tuple[dict, list]:
    """``(JSON, rows)``: every configuration's means with their intervals and the files written (what
    ``hjverify experiment`` prints)."""
    brief = {f: {k: v for k, v in a.items() if isinstance(v, dict) and "mean" in v}
             for f, a in analysis["agents"].items()}
    result = {"system": analysis["system"], "seeds": analysis["seeds"], "episodes": analysis["episodes"],
              "agents": brief, "grid_baseline": analysis.get("grid_baseline"), "outputs": [str(p) for p in paths]}
    rows = [(f"[{f}]", ", ".join(f"{k} {v['mean']:.3g} [{v['lo']:.3g}, {v['hi']:.3g}]" for k, v in a.items()))
            for f, a in brief.items()]
    return result, rows + [("output", str(p)) for p in paths]


__all__ = ["CONFIGS", "ExperimentSettings", "analyse", "evaluate", "run_experiment", "summary", "write_report"]
