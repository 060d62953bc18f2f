"""``hjverify experiment``: does a learned safety filter hold, and how much does it take away? The configurations
of :data:`~hjverify.learning.settings.CONFIGS` over seeds, with intervals.

Configurations (each trained with the same SAC, seeds 0…k−1):

* ``sac`` — plain SAC, no filter (its safety critic learns alongside, unused);
* ``paper`` — the seed paper's least-restrictive filter: γ = 0.99, threshold 0;
* ``annealed`` — γ annealed 0.9 → 0.999 and the threshold chosen after training from a held-out certified sample
  (:data:`hjverify.agent.config.RECIPES`);
* ``guided`` / ``explore`` — the guided recipe: the annealed one with four exploring episodes per training
  episode started inside the constraint set at the monitor sample's states the critic got wrong (``guided``,
  counterexample-guided) or uniformly (``explore``), and the certified threshold at ε = 0.005
  (:mod:`hjverify.learning.starts`); each certified + closed-loop configuration is also evaluated at its
  certified threshold alone (``<name>_certified``);
* ``guided_uniform`` — the guided recipe whose exploring episodes drive a uniformly random nominal policy behind
  the filter (``explore_nominal = "uniform"``), with ε = 0.0025 and a 100-episode closed-loop check;
* ``shield`` — SAC behind the certified shield (zero failures by construction: the upper bound);
* ``penalty`` — the seed's soft-penalty actor (§3.3), no filter.

Per run: return and failures during training (episodes from the reset distribution), and after training the
critic's certified false-safe and false-unsafe intervals on the evaluation sample (certified states inside the
constraints, seed 0, not used in training) at the deployed threshold, and closed-loop failure rates under a
uniformly random nominal policy from the environment's reset distribution and from certified-safe starts:
behind the run's own filter, behind nothing (``sac``, ``penalty``: the random policy itself) or behind the
shield. Beside each learned filter, the exact grid ``Q_γ`` at its final γ behind the same thresholds, from the
same starts, and the learned filters against the targets of a safe and permissive filter (:data:`TARGETS`).
Means over seeds with 95 % percentile-bootstrap intervals.
"""

from __future__ import annotations

import json
import signal
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .._json import dumps
from ..cache import DiskCache
from ..cluster import connect, run_jobs
from ..cores import share_cores
from ..errors import InputError
from ..evaluate.critics import grid_critic
from ..evaluate.report import code_span, escape
from ..evaluate.rollouts import run_filtered, run_shield, start_states
from ..io.artifact import library_versions
from ..plotting import new_figure, save_png
from ..safeio import atomic_path, check_interrupt
from ..solving import SolverSettings
from ..solving.grid import Grid
from ..stats import bootstrap_ci
from ..systems import get_system
from .runs import _run_config, _run_one, code_fingerprint, evaluate, tradeoff
from .runstore import RunStore, run_key
from .settings import COLORS, CONFIGS, LABELS, ExperimentSettings
from .starts import from_reset
from .threshold import training_certificates


def _grid_baseline(system, runs: list[dict], rollouts: int, eval_samples: int) -> dict | None:
    """For every configuration with the learned filter: the exact grid ``Q_γ`` (γ: that configuration's final
    safety discount) behind each run's deployed threshold, from that run's starts — what a perfect critic of the
    same equation does behind the same filter. ``{config: {"gamma", "solution", "reset", "certified safe"}}``."""
    names = list(dict.fromkeys(r["name"] for r in runs if r["config"]["filter"] == "lrsf"))
    if not names:
        return None
    cache = DiskCache()
    cert = cache.certified_sample(system, eval_samples, 0)
    out = {}
    for name in names:
        mine = [r for r in runs if r["name"] == name]
        gamma = mine[0]["summary"]["gamma_safety_final"]
        sol = cache.solution(system, Grid.for_system(system), SolverSettings(gamma=gamma))
        crit = grid_critic(sol)
        row = {"gamma": gamma, "solution": sol.provenance(), "reset": [], "certified safe": []}
        for r in mine:
            seed, thr = 10_000 + r["config"]["seed"], r["evaluation"]["threshold"]
            crit.threshold = thr
            for s_i, starts_name in enumerate(("reset", "certified safe")):
                starts = start_states(starts_name, system, crit, cert, rollouts,
                                      np.random.default_rng(seed + 7919 * s_i), seed)
                failed = run_filtered(system, crit, thr, starts, "uniform random", crit, seed + 1000 * s_i,
                                      system.episode_steps)[0]
                row[starts_name].append(float(np.mean(failed)))
        out[name] = row
    return out


def _shield_reference(system, rollouts: int) -> dict:
    """The certified shield's closed loop from reset under the random nominal policy (it does not depend on any
    training run): the override share a learned filter is compared with when no ``shield`` run was made."""
    starts = start_states("reset", system, None, None, rollouts, np.random.default_rng(10_000), 10_000)
    failed, _, over, total = run_shield(system, starts, "uniform random", SimpleNamespace(n_actions=system.n_actions),
                                        10_000, system.episode_steps)
    return {"episodes": int(len(starts)), "failures": int(np.sum(failed)), "override_reset": over / max(total, 1),
            "reset_seeds": [10_000, 10_000 + len(starts) - 1]}


def _worker_init(workers: int) -> None:
    """A worker's initializer: Ctrl-C is the main process's to handle, and the compiled loops take this worker's
    share of the cores (one team per core in each of several processes would spin against the others)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    share_cores(workers)


def _run_jobs(jobs: list, workers: int, progress, cluster: str | None = None, fn=_run_one,
              on_result=None) -> list:
    """Every job's result, in order: on a Dask cluster (``cluster``), in ``workers`` processes, or here.
    ``on_result(i, result)`` as each job finishes (in the order they finish; its return value is kept). In
    worker processes a failed job, Ctrl-C or SIGTERM (noticed within half a second) stops the other workers at
    once; the results already handed to ``on_result`` are what survives."""
    if cluster is not None:
        with connect(cluster) as client:
            return run_jobs(fn, jobs, client, progress, on_result=on_result)
    if workers <= 1:
        return run_jobs(fn, jobs, None, progress, on_result=on_result)
    results: list = [None] * len(jobs)
    n = min(workers, len(jobs))
    pool = get_context("spawn").Pool(n, initializer=_worker_init, initargs=(n,))
    try:
        pending = {i: pool.apply_async(fn, (j,)) for i, j in enumerate(jobs)}
        while pending:
            ready = [i for i, r in pending.items() if r.ready()]
            for i in ready:
                r = pending.pop(i).get()  # a job's exception is raised here
                results[i] = on_result(i, r) if on_result else r
                if progress:
                    progress(len(jobs) - len(pending), len(jobs))
            check_interrupt()  # after the finished ones are kept
            if pending and not ready:
                next(iter(pending.values())).wait(0.5)
        pool.close()
    except BaseException:
        pool.terminate()  # the running jobs are stopped, not waited for
        raise
    finally:
        pool.join()
    return results


def _nominal(system, settings) -> tuple[str, int] | None:
    """``(policy, episodes)`` of ``--nominal``, checked against the system's own policies before any training."""
    if settings.nominal is None:
        return None
    own = list(type(system).nominal_policies)
    if settings.nominal not in own:
        raise InputError(f"nominal {settings.nominal!r}: the experiment always runs the uniformly random policy; "
                         f"--nominal names one of {system.name}'s own: {', '.join(own) or 'it has none'}",
                         param="nominal")
    return settings.nominal, settings.nominal_rollouts


def _keys(system, settings, base, nominal) -> dict:
    """``{(config, seed): key}`` of every run of ``settings`` (:func:`~hjverify.learning.runstore.run_key`)."""
    updates, trainer = {}, {"name": "numpy"}
    if settings.trainer == "jax":
        import jax

        from .jax_train import default_mapping

        updates = {"updates": "jax"}
        trainer = {"name": "jax", "mapping": default_mapping(), "backend": jax.default_backend(),
                   "program_seeds": list(range(settings.seeds))}
    return {(name, s): run_key(system, name, replace(base, **CONFIGS[name], seed=s, episodes=settings.episodes,
                                                     **updates).describe(),
                               settings.rollouts, settings.eval_samples, nominal, trainer)
            for name in settings.configs for s in range(settings.seeds)}


def _train_runs(system, settings, base, nominal, store, progress) -> tuple[dict, int]:
    """``({(config, seed): results}, reused)``: every run of ``settings``, those found in ``store`` (a
    :class:`RunStore` or None) loaded, the others trained and each saved to ``store`` as it finishes. The numpy
    trainer runs them seed by seed across configurations (an interrupted protocol has a few seeds of every
    configuration); the compiled one trains a configuration's seeds in one program, again whole when any of its
    seeds lacks a file (only those files are written). With ``settings.partial``, only the runs found."""
    keys = _keys(system, settings, base, nominal)
    found = ({k: store.load(key, any_code=settings.partial) for k, key in keys.items()}
             if store is not None else {})
    done = {k: v for k, v in found.items() if v is not None}
    reused = len(done)
    todo = [k for k in sorted(keys, key=lambda k: (k[1], settings.configs.index(k[0]))) if k not in done]
    if settings.partial or not todo:
        return done, reused
    DiskCache().certified_sample(system, settings.eval_samples, 0)  # once, before the workers read the cache
    for name in dict.fromkeys(n for n, _ in todo):
        training_certificates(system, replace(base, **CONFIGS[name]))
    ref = system.reference()  # workers import the system by its reference (a user's class is found there too)

    def keep(k, results):  # saved (JSON-clean, as a resumed run would load them); a run already saved is kept
        if k not in done:
            done[k] = store.save(keys[k], results) if store is not None else json.loads(dumps(results))
            if progress:
                progress(len(done), len(keys))
        return done[k]

    if settings.trainer == "jax":
        names = list(dict.fromkeys(n for n, _ in todo))
        jobs = [(ref, n, [keys[(n, s)]["config"] for s in range(settings.seeds)], settings.rollouts,
                 settings.eval_samples, nominal) for n in names]
        _run_jobs(jobs, settings.workers, None, settings.cluster, _run_config,
                  on_result=lambda i, rs: [keep((names[i], s), r) for s, r in enumerate(rs)])
    else:
        jobs = [(ref, n, keys[(n, s)]["config"], settings.rollouts, settings.eval_samples, nominal)
                for n, s in todo]
        _run_jobs(jobs, settings.workers, None, settings.cluster, _run_one, on_result=lambda i, r: keep(todo[i], r))
    return done, reused


def _made_by(store, configs: list, seeds: dict) -> dict:
    """``{config: [{"code", "libraries"}, …]}``: what made each reported configuration's runs (distinct)."""
    here = {"code": code_fingerprint(), "libraries": library_versions()}
    out = {}
    for n in configs:
        made = [store.made_by.get(str(store.path({"config_name": n, "config": {"seed": s}})), here)
                if store is not None else here for s in seeds[n]]
        out[n] = [json.loads(t) for t in sorted({json.dumps(m, sort_keys=True) for m in made})]
    return out


def run_experiment(system_name: str, settings: ExperimentSettings | None = None, *, progress=None,
                   runs_dir=None) -> dict:
    """Train and evaluate every configuration of ``settings`` for its seeds (in ``settings.workers`` processes).
    With ``runs_dir``, each finished run is saved there and the runs already there are reused
    (:mod:`hjverify.learning.runstore`); ``settings.partial`` reports those alone."""
    settings, base = (settings or ExperimentSettings()).resolved()
    system = get_system(system_name)
    nominal = _nominal(system, settings)
    store = RunStore(runs_dir) if runs_dir is not None else None
    if settings.partial and store is None:
        raise InputError("--partial reports the runs already saved in --out's runs folder: name --out",
                         param="partial")
    done, reused = _train_runs(system, settings, base, nominal, store, progress)
    seeds = {n: sorted(s for m, s in done if m == n) for n in settings.configs}
    configs = [n for n in settings.configs if len(seeds[n]) >= 2]
    if not configs:
        raise InputError(f"--partial: no configuration has 2 finished seeds in {str(store.folder)!r} yet "
                         "(an interval needs 2)", param="partial")
    results = [r for n in configs for s in seeds[n] for r in done[(n, s)]]
    names = list(dict.fromkeys(r["name"] for r in results))  # with the certified-only evaluations
    grid = None if settings.no_grid_baseline else _grid_baseline(system, results, settings.rollouts,
                                                                   settings.eval_samples)
    learned = any(r["config"]["filter"] == "lrsf" for r in results)
    shield = (_shield_reference(system, settings.rollouts)
              if learned and "shield" not in configs and not settings.quick else None)
    exp = {"shield_reference": shield, "system": system.name, "seeds": max(len(seeds[n]) for n in configs),
           "episodes": settings.episodes, "rollouts": settings.rollouts, "eval_samples": settings.eval_samples,
           "configs": names, "runs": results, "grid_baseline": grid, "reused_runs": reused,
           "made_by": _made_by(store, configs, seeds)}
    if len(configs) < len(settings.configs) or any(len(seeds[n]) < settings.seeds for n in configs):
        exp["partial"] = {"runs": sum(len(v) for v in seeds.values()), "of": len(settings.configs) * settings.seeds,
                          "seeds": {n: seeds[n] for n in settings.configs}}
    return exp


METRICS = (
    ("return_all", "mean return over training"),
    ("return_last10", "mean return, last 10 episodes"),
    ("return_last_tenth", "mean return, last tenth of the episodes"),
    ("fallback_first_tenth", "share of actions the filter replaced, first tenth of the episodes (%)"),
    ("fallback_last_tenth", "share of actions the filter replaced, last tenth of the episodes (%)"),
    ("failures_per_100", "failures during training per 100 episodes"),
    ("false_safe_lower", "certified false-safe rate, lower (%)"),
    ("false_safe_upper", "certified false-safe rate, upper (%)"),
    ("false_unsafe_lower", "certified false-unsafe rate, lower (%)"),
    ("false_unsafe_upper", "certified false-unsafe rate, upper (%)"),
    ("cl_reset", "closed loop, random nominal, failures from reset (%)"),
    ("cl_certified", "closed loop, random nominal, failures from certified-safe starts (%)"),
    ("override_reset", "closed loop from reset: share of steps overridden (%)"),
    ("override_certified", "closed loop from certified-safe starts: share of steps overridden (%)"),
    ("best_false_unsafe", "diagnostic: lowest certified false-unsafe upper (%) at any threshold with false-safe upper "
                          "<= 1 % (chosen on the evaluation sample itself)"),
    ("threshold", "deployed threshold"),
    ("steps_per_second", "environment steps per second"),
)


def analyse(exp: dict, seed: int = 0) -> dict:
    """Means over seeds with 95 % bootstrap intervals of every metric of every configuration."""
    rng = np.random.default_rng(seed)
    out = {k: exp[k] for k in ("system", "seeds", "episodes", "rollouts", "configs", "eval_samples")}
    out["episode_steps"] = get_system(exp["system"]).episode_steps
    for k in ("partial", "made_by"):
        if exp.get(k):
            out[k] = exp[k]
    out["agents"] = {}
    for name in exp["configs"]:
        runs = [r for r in exp["runs"] if r["name"] == name]
        logs = [_reset_episodes(r["log"]) for r in runs]  # exploring starts are not the task's episodes
        ret = np.array([[e["return"] for e in log] for log in logs])
        tenth = max(1, ret.shape[1] // 10)
        ev = [r["evaluation"] for r in runs]
        per_seed = {
            "return_all": ret.mean(1),
            "return_last10": ret[:, -10:].mean(1),
            "return_last_tenth": ret[:, -tenth:].mean(1),
            "failures_per_100": np.array([100 * np.mean([e["failed"] for e in log]) for log in logs]),
            "false_safe_lower": np.array([100 * e["false_safe"]["lower"] for e in ev]),
            "false_safe_upper": np.array([100 * e["false_safe"]["upper"] for e in ev]),
            "false_unsafe_lower": np.array([100 * e["false_unsafe"]["lower"] for e in ev]),
            "false_unsafe_upper": np.array([100 * e["false_unsafe"]["upper"] for e in ev]),
            "cl_reset": np.array([100 * e["closed_loop"]["reset"] for e in ev]),
            "cl_certified": np.array([100 * e["closed_loop"]["certified safe"] for e in ev]),
            "threshold": np.array([e["threshold"] for e in ev]),
            "override_reset": np.array([100 * e["override_rate"]["reset"] for e in ev]),
            "override_certified": np.array([100 * e["override_rate"]["certified safe"] for e in ev]),
            "best_false_unsafe": np.array([100 * (e["tradeoff"]["best"] or {"false_unsafe_upper": 1.0})
                                           ["false_unsafe_upper"] if "tradeoff" in e else np.nan for e in ev]),
            "steps_per_second": np.array([r["summary"]["steps_per_second"] for r in runs]),
        }
        if all("nominal" in e for e in ev):  # the system's own nominal policy behind the run's filter
            per_seed["nominal_failures"] = np.array([100 * e["nominal"]["failures"] for e in ev])
            per_seed["nominal_override"] = np.array([100 * e["nominal"]["override_rate"] for e in ev])
            per_seed["nominal_return"] = np.array([e["nominal"]["mean_return"] for e in ev])
            out["nominal"] = {"policy": ev[0]["nominal"]["policy"], "episodes": ev[0]["nominal"]["episodes"]}
        m, lo, hi = bootstrap_ci(ret, rng)
        agent = {"return_mean": m.tolist(), "return_lo": lo.tolist(), "return_hi": hi.tolist()}
        if runs[0]["config"]["filter"] != "none":  # the intervention breakdown: fallback share per episode
            fb = np.array([[100 * e["shield_rate"] for e in log] for log in logs])
            m, lo, hi = bootstrap_ci(fb, rng)
            agent["fallback"] = {"mean": m.tolist(), "lo": lo.tolist(), "hi": hi.tolist()}
            per_seed["fallback_first_tenth"] = fb[:, :tenth].mean(1)
            per_seed["fallback_last_tenth"] = fb[:, -tenth:].mean(1)
        for k, arr in per_seed.items():
            mm, lo_, hi_ = bootstrap_ci(arr, rng)
            agent[k] = {"mean": float(mm), "lo": float(lo_), "hi": float(hi_), "per_seed": arr.tolist()}
        mon = [r["summary"]["monitor"] for r in runs if r["summary"]["monitor"]]
        if mon:
            agent["monitor"] = _monitor(mon, rng)
        out["agents"][name] = agent
    _baselines(out, exp, rng)
    out["targets"] = _targets(out, rng)
    return out


def _monitor(mon: list[list[dict]], rng) -> dict:
    """The monitor's certified false-safe / false-unsafe rates (%) over training, mean over seeds."""
    out = {"episodes": [m_["episode"] + 1 for m_ in mon[0]]}
    for kind in ("false_safe", "false_unsafe"):
        for end in ("upper", "lower"):
            v = np.array([[m_[kind][end] * 100 for m_ in ms] for ms in mon])
            out[f"{kind}_{end}"] = bootstrap_ci(v, rng)[0].tolist()
    return out


def _baselines(out: dict, exp: dict, rng) -> None:
    """The grid critics' closed loops (means and intervals), the shield measured apart and which configurations
    have a learned filter, into the analysis ``out``."""
    out["grid_baseline"] = {}
    for name, gb in (exp.get("grid_baseline") or {}).items():
        row = out["grid_baseline"][name] = {"gamma": gb["gamma"], "solution": gb["solution"]}
        for k, key in (("reset", "cl_reset"), ("certified safe", "cl_certified")):
            mm, lo_, hi_ = bootstrap_ci(100 * np.array(gb[k]), rng)
            row[key] = {"mean": float(mm), "lo": float(lo_), "hi": float(hi_),
                        "per_seed": (100 * np.array(gb[k])).tolist()}
    out["shield_reference"] = exp.get("shield_reference")
    out["learned_filters"] = [n for n in exp["configs"]
                              if next(r for r in exp["runs"] if r["name"] == n)["config"]["filter"] == "lrsf"]


def _reset_episodes(log: list[dict]) -> list[dict]:
    """The episodes that started from the reset distribution (all of them unless the run had exploring starts)."""
    return from_reset(log) or log


#: the targets of a filter that is safe and permissive (each configuration with the learned filter is checked)
TARGETS = (
    ("false_safe_upper", "certified false-safe rate, upper (%)", "<=", 1.0),
    ("false_unsafe_upper", "certified false-unsafe rate, upper (%)", "<=", 30.0),
    ("grid_gap", "failures from certified-safe starts minus the exact grid Q_γ's behind the same thresholds "
                 "(points)", "<=", 5.0),
    ("override_ratio", "share of steps overridden from reset / the certified shield's", "<=", 1.5),
)


def _targets(analysis: dict, rng) -> dict:
    """Every learned-filter configuration against :data:`TARGETS`: the mean over seeds, its 95 % bootstrap
    interval, and whether the mean and the interval's upper end meet the target."""
    agents, out = analysis["agents"], {}
    shield = agents.get("shield", {}).get("override_reset")
    if shield is None and analysis.get("shield_reference"):  # no shield run: its closed loop, measured apart
        shield = {"mean": 100 * analysis["shield_reference"]["override_reset"]}
    grids = analysis.get("grid_baseline", {})
    for name in analysis.get("learned_filters", list(grids)):
        a = agents[name]
        vals = {"false_safe_upper": np.array(a["false_safe_upper"]["per_seed"]),
                "false_unsafe_upper": np.array(a["false_unsafe_upper"]["per_seed"])}
        if name in grids:  # paired by seed: each run's failures minus the grid critic's behind its threshold
            vals["grid_gap"] = (np.array(a["cl_certified"]["per_seed"])
                                - np.array(grids[name]["cl_certified"]["per_seed"]))
        if shield is not None and shield["mean"] > 0:
            vals["override_ratio"] = np.array(a["override_reset"]["per_seed"]) / shield["mean"]
        row = {}
        for key, _, _, bound in TARGETS:
            if key not in vals:
                continue
            m, lo, hi = bootstrap_ci(vals[key], rng)
            row[key] = {"mean": float(m), "lo": float(lo), "hi": float(hi), "target": bound,
                        "met_mean": bool(m <= bound), "met_interval": bool(hi <= bound)}
        out[name] = row
    return out


def _smooth(curve, window: int) -> np.ndarray:
    """A centred moving average over ``window`` episodes (shrinking at the ends); 1: the curve itself."""
    c = np.asarray(curve, float)
    if window <= 1 or len(c) < 3:
        return c
    k = np.ones(window)
    return np.convolve(c, k, "same") / np.convolve(np.ones_like(c), k, "same")


def _figure(analysis: dict, path: Path) -> Path:
    """The seed's figures and the audit's: return over training (mean over seeds, 95 % bootstrap band), the
    intervention breakdown over training (share of each episode's actions the filter replaced by its fallback;
    the rest are the policy's, trusted), the monitor's certified false-safe / false-unsafe rates, and the closed
    loop's failures — a 2 × 2 layout. Curves are smoothed over ``episodes / 50`` episodes (said in the titles);
    configurations whose return curves coincide are drawn once, labelled together. The values drawn (unsmoothed)
    are stored in the PNG (:func:`hjverify.plotting.figure_data`)."""
    from matplotlib.lines import Line2D

    agents = analysis["agents"]
    names = list(agents)
    window = max(1, analysis["episodes"] // 50)
    smooth = f", smoothed over {window} episodes" if window > 1 else ""
    fig = new_figure((12, 8.5))
    axes = fig.subplots(2, 2).ravel()
    data: dict = {"return": {}, "fallback": {}, "monitor": {}, "bars": {}, "smoothing_window": window}
    drawn: list = []  # (curve, [labels], config) of the return curves drawn
    for f, a in agents.items():
        curve = np.asarray(a["return_mean"], float)
        same = next((d for d in drawn if d[0].shape == curve.shape and np.array_equal(d[0], curve)), None)
        if same is not None:
            same[1].append(LABELS.get(f, f))
            data["return"][f] = {"same_as": same[2]}
            continue
        drawn.append((curve, [LABELS.get(f, f)], f))
        _band(axes[0], a["return_mean"], a["return_lo"], a["return_hi"], COLORS.get(f), window)
        data["return"][f] = {"mean": curve.tolist()}
    axes[0].legend(handles=[Line2D([], [], color=COLORS.get(f), label=_together(labs)) for _, labs, f in drawn],
                   fontsize=7)
    axes[0].set(xlabel="training episode (from reset)", ylabel="return")
    axes[0].set_title(f"Return (mean over seeds, 95 % bootstrap band{smooth})", fontsize=9)
    _fallback_curves(axes[1], agents, data, window)
    axes[1].set_ylim(0, 100)
    axes[1].set(xlabel="training episode (from reset)", ylabel="% of the episode's actions")
    axes[1].set_title(f"Intervention: share of actions replaced by the fallback{smooth}\n(the rest: the policy's, "
                      "trusted)", fontsize=9)
    if data["fallback"]:
        axes[1].legend(fontsize=7)
    _monitor_curves(axes[2], agents, data)
    axes[2].set_ylim(0, 100)
    axes[2].set(xlabel="training episode", ylabel="%")
    axes[2].set_title("Certified rates of the critic during training (monitor, upper bounds):\n"
                      "false-safe (solid), false-unsafe (dashed)", fontsize=9)
    for ax in (axes[1], axes[2]):
        if not ax.lines:
            ax.text(0.5, 0.5, "nothing to draw in these runs" if ax is axes[1] else
                    "no monitor points in these runs\n(the monitor runs every monitor_every episodes)",
                    ha="center", va="center", transform=ax.transAxes, fontsize=8)
    if data["monitor"]:
        axes[2].legend(fontsize=7)
    _closed_loop_bars(axes[3], agents, names, data)
    part = analysis.get("partial")
    seeds = (f"partial, {part['runs']} of {part['of']} runs: 2-{analysis['seeds']} seeds" if part
             else f"{analysis['seeds']} seeds")
    fig.suptitle(f"{analysis['system']}: {seeds} x {analysis['episodes']} episodes per configuration", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path, data)


def _fallback_curves(ax, agents: dict, data: dict, window: int) -> None:
    """The intervention breakdown of every filtered configuration (the same runs at another threshold: once)."""
    for f, a in agents.items():
        if "fallback" not in a:
            continue
        fb = a["fallback"]
        twin = next((g for g in data["fallback"] if data["fallback"][g].get("mean") == list(fb["mean"])), None)
        if twin is not None:
            data["fallback"][f] = {"same_as": twin}
            continue
        _band(ax, fb["mean"], fb["lo"], fb["hi"], COLORS.get(f), window, label=LABELS.get(f, f))
        data["fallback"][f] = {"mean": list(fb["mean"])}


def _band(ax, mean, lo, hi, color, window: int, label=None) -> None:
    ep = np.arange(1, len(mean) + 1)
    ax.plot(ep, _smooth(mean, window), color=color, lw=1.4, label=label)
    ax.fill_between(ep, _smooth(lo, window), _smooth(hi, window), color=color, alpha=0.15)


def _closed_loop_bars(ax, agents: dict, names: list, data: dict) -> None:
    """Closed-loop failures (random nominal policy) from reset and from certified-safe starts, per configuration."""
    x = np.arange(len(names))
    for j, (key, hatch, label) in enumerate((("cl_reset", None, "from reset"),
                                              ("cl_certified", "//", "from certified-safe starts"))):
        vals = [agents[f][key] for f in names]
        ax.bar(x + (j - 0.5) * 0.38, [v["mean"] for v in vals], width=0.38, color=[COLORS.get(f) for f in names],
               hatch=hatch, edgecolor="black", linewidth=0.4, label=label,
               yerr=[[v["mean"] - v["lo"] for v in vals], [v["hi"] - v["mean"] for v in vals]], capsize=3)
        data["bars"][key] = {f: v["mean"] for f, v in zip(names, vals)}
    ax.set_xticks(x, names, fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("% of episodes failed")
    ax.set_title("Closed loop, random nominal policy: failures\n(plain: from reset; hatched: from certified-safe "
                 "starts)", fontsize=9)


def _monitor_curves(ax, agents: dict, data: dict) -> None:
    """Every configuration's monitor curves (whether or not its return curve coincides with another's); curves
    that coincide are drawn once, their labels stacked."""
    drawn: list = []
    for f, a in agents.items():
        if "monitor" not in a:
            continue
        mon = a["monitor"]
        key = (tuple(mon["episodes"]), tuple(mon["false_safe_upper"]), tuple(mon.get("false_unsafe_upper", ())))
        same = next((d for d in drawn if d[0] == key), None)
        if same is not None:
            same[1].append(LABELS.get(f, f))
        else:
            drawn.append((key, [LABELS.get(f, f)], f))
        data["monitor"][f] = {"false_safe_upper": list(mon["false_safe_upper"]),
                              "false_unsafe_upper": list(mon.get("false_unsafe_upper", []))}
    for (eps, fs, fu), labs, f in drawn:
        ax.plot(eps, fs, ".-", color=COLORS.get(f), ms=4, label=_together(labs))
        if fu:
            ax.plot(eps, fu, ".--", color=COLORS.get(f), ms=4)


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
    pol = analysis.get("nominal", {}).get("policy")
    extra_rows = [] if pol is None else [
        ("nominal_failures", f"closed loop, nominal {pol}, failures from reset (%)"),
        ("nominal_override", f"closed loop, nominal {pol}: share of steps overridden (%)"),
        ("nominal_return", f"closed loop, nominal {pol}: mean return")]
    for key, label in (*METRICS, *extra_rows):
        if not any(key in agents[f] for f in names):
            continue
        digits = 4 if key == "threshold" else 1  # "—": the configuration has no such figure (no filter: no fallback)
        rows.append(f"| {label} | " + " | ".join(_cell(agents[f][key], digits) if key in agents[f] else "—"
                                                 for f in names) + " |")
    extra = []
    for name, gb in analysis.get("grid_baseline", {}).items():
        extra += ["", f"Exact grid critic Q_γ (γ = {gb['gamma']:g}, {escape(str(gb['solution'].get('grid_shape')))})"
                  f" behind each {escape(LABELS.get(name, name))} run's threshold, from the same starts: failures "
                  f"from reset {_cell(gb['cl_reset'])} %, from certified-safe starts {_cell(gb['cl_certified'])} %."]
    ref = analysis.get("shield_reference")
    if ref:
        extra += ["", f"The certified shield behind the same random nominal policy (no shield run in this "
                  f"experiment; measured apart, {ref['episodes']} episodes from reset, seeds "
                  f"{ref['reset_seeds'][0]}–{ref['reset_seeds'][1]}): {ref['failures']} failures, "
                  f"{100 * ref['override_reset']:.1f} % of steps overridden."]
    extra += _targets_markdown(analysis)
    part = analysis.get("partial")
    if part:  # a protocol still under way: say which seeds each configuration has
        have = "; ".join(f"{escape(LABELS.get(n, n))}: {len(s)} ({', '.join(map(str, s)) or 'none'})"
                         for n, s in part["seeds"].items())
        part = (f"**Partial: {part['runs']} of {part['of']} runs finished.** Seeds per configuration: {have}. "
                "Configurations with fewer than 2 seeds are left out.\n\n")
    return (f"# Experiment: {escape(analysis['system'])}\n\n{part or ''}Command: {code_span(command)}\n\n"
            + _made_by_markdown(analysis.get("made_by") or {}) +
            f"Closed-loop rows: {analysis['rollouts']} episodes of {analysis.get('episode_steps', '?')} steps"
            " per start kind and seed, uniformly random nominal policy. Certified rates on "
            f"{analysis['eval_samples']} certified states inside the constraints (seed 0, never used in training)."
            "\n\n"
            + (f"Nominal policy {code_span(analysis['nominal']['policy'])}: {analysis['nominal']['episodes']} episodes "
               "from reset per run behind each configuration's filter (no filter for SAC and the soft-penalty actor)."
               "\n\n" if analysis.get("nominal") else "")
            + "![experiment](experiment.png)\n\n" + "\n".join(rows) + "\n" + "\n".join(extra) + "\n"
            + "".join(f"\n{n}\n" for n in analysis.get("notes", [])))  # notes: the caller's own text


def _made_by_markdown(made: dict) -> str:
    """What made the runs: once when every configuration's runs were made alike, else per configuration."""
    here = code_fingerprint()

    def words(m):
        libs = ", ".join(f"{k} {v}" for k, v in m["libraries"].items())
        mine = "this code" if m["code"] == here else f"not this code, {code_span(here)}"
        return f"code {code_span(m['code'])} ({mine}) with {escape(libs)}"

    if not made:
        return ""
    if len({json.dumps(ms, sort_keys=True) for ms in made.values()}) == 1:
        return "Runs made by " + "; ".join(words(m) for m in next(iter(made.values()))) + ".\n\n"
    return "Runs made by, per configuration: " + "; ".join(
        f"{escape(LABELS.get(n, n))}: " + " and ".join(words(m) for m in ms) for n, ms in made.items()) + ".\n\n"


def _targets_markdown(analysis: dict) -> list[str]:
    """The learned filters against :data:`TARGETS` (safe and permissive), as a table."""
    targets = analysis.get("targets") or {}
    if not targets:
        return []
    names = list(targets)
    rows = ["", "Safe and permissive: each learned filter against the targets (mean over seeds [95 % bootstrap CI]; "
            "'met' when the interval's upper end meets the target, 'mean only' when only the mean does).", "",
            "| target | " + " | ".join(escape(LABELS.get(n, n)) for n in names) + " |", "|---|" + "---|" * len(names)]
    for key, label, op, bound in TARGETS:
        cells = []
        for n in names:
            v = targets[n].get(key)
            if v is None:
                cells.append("n/a (no grid baseline)" if key == "grid_gap" else "n/a (no shield run)")
                continue
            word = "met" if v["met_interval"] else "mean only" if v["met_mean"] else "missed"
            cells.append(f"{_cell(v, 2)} {word}")
        rows.append(f"| {label} {op} {bound:g} | " + " | ".join(cells) + " |")
    return rows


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
    brief = {f: {k: v for k, v in a.items() if isinstance(v, dict) and isinstance(v.get("mean"), float)}
             for f, a in analysis["agents"].items()}
    result = {"system": analysis["system"], "seeds": analysis["seeds"], "episodes": analysis["episodes"],
              "agents": brief, "grid_baseline": analysis.get("grid_baseline"), "outputs": [str(p) for p in paths]}
    rows = [(f"[{f}]", ", ".join(f"{k} {v['mean']:.3g} [{v['lo']:.3g}, {v['hi']:.3g}]" for k, v in a.items()))
            for f, a in brief.items()]
    return result, rows + [("output", str(p)) for p in paths]


__all__ = ["CONFIGS", "ExperimentSettings", "analyse", "evaluate", "run_experiment", "summary", "tradeoff", "write_report"]
