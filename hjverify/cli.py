"""Command line: thin commands over library calls. Data on stdout, progress and errors on stderr.

Options that configure a solve or a training run are generated from the fields of
:class:`~hjverify.solver.SolverSettings` and :class:`~hjverify.learning.TrainConfig` (their defaults, help text
and choices), and validated there; this module only translates. Library errors
(:class:`~hjverify.errors.HjverifyError`) become one line on stderr and exit status 2, in :func:`main`.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from dataclasses import MISSING, fields
from pathlib import Path

from ._json import dumps
from .errors import HjverifyError
from .progress import Bar, enabled


class UsageError(HjverifyError):
    """Bad command-line input found by the command line itself."""


def parse_grid(text: str | None):
    if text is None:
        return None
    try:
        sizes = [int(t) for t in text.split(",")]
    except ValueError:
        raise UsageError(f"--grid {text!r} is not a node count or a comma-separated list of counts") from None
    if any(n < 2 for n in sizes):
        raise UsageError(f"--grid {text!r}: every axis needs at least 2 nodes")
    return sizes[0] if len(sizes) == 1 else sizes


def _table(rows: list[tuple[str, object]]) -> str:
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {f'{v:.6g}' if isinstance(v, float) else v}" for k, v in rows)


# ---------------------------------------------------------------------------------------------------------
# Options from dataclass fields


def _int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None


def finite_float(text: str) -> float:
    """A float option: a finite number (``nan`` and ``inf`` are refused where they enter)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


MAX_SEED = 2**32 - 1


def seed_int(text: str) -> int:
    """A seed option: an integer in [0, 2**32 - 1] (what numpy, torch and Gymnasium all accept)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{v} is outside [0, {MAX_SEED}]")
    return v


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2), like every other hjverify error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


_PARSERS = {"float": finite_float, "int": int, "str": str, "int | None": int, "float | None": finite_float,
            "tuple[int, ...]": _int_tuple}


def add_field_options(parser, cls, names) -> None:
    """Add ``--field-name`` options for the given fields of dataclass ``cls``; unset options stay absent."""
    for f in fields(cls):
        if f.name not in names:
            continue
        choices = f.metadata.get("choices")
        choices = choices() if callable(choices) else choices
        default = f.default if f.default is not MISSING else None
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        kind = seed_int if f.name == "seed" else _PARSERS[str(f.type)]
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=kind,
                            choices=choices, default=argparse.SUPPRESS,
                            help=f"{f.metadata['help']} (default: {shown})")


def field_values(args, cls, **fixed) -> dict:
    """The options of :func:`add_field_options` that were given, as keyword arguments for ``cls``."""
    out = {f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)}
    return {**out, **fixed}


SOLVE_FIELDS = ("gamma", "tol", "max_iterations", "horizon", "dtype", "kernel", "devices", "ordering", "steps")
TRAIN_FIELDS = ("episodes", "seed", "filter", "gamma", "gamma_safety", "threshold", "hidden", "lr", "safety_lr",
                "batch_size", "buffer_size", "learning_starts", "tau", "target_entropy_scale", "updates_per_step",
                "safety_updates_per_step", "max_episode_steps", "gamma_safety_end", "gamma_safety_period",
                "gamma_safety_decay", "threshold_rule", "threshold_epsilon", "threshold_samples", "monitor_every",
                "monitor_samples", "updates")


# ---------------------------------------------------------------------------------------------------------
# Commands


def cmd_solve(args) -> int:
    from .artifacts import default_solution_path, save_solution
    from .grid import Grid
    from .progress import SolveProgress
    from .safeio import check_output
    from .solver import SolverSettings, solve
    from .systems import get_system

    system = get_system(args.system)
    grid = Grid.for_system(system, parse_grid(args.grid))
    settings = SolverSettings(**field_values(args, SolverSettings))
    out = check_output(args.out or default_solution_path(system.name, settings.gamma, grid.shape,
                                                            horizon=settings.horizon))
    progress = SolveProgress(settings)
    try:
        sol = solve(system, grid, settings, progress=progress if progress.bar.show else None)
    finally:
        progress.close()
    save_solution(sol, out)
    summary = {**sol.summary(), "output": str(out)}
    if args.format == "json":
        print(dumps(summary))
        return 0
    print(_table([
        ("system", summary["system"]),
        ("gamma", summary["gamma"]),
        ("grid", "x".join(map(str, summary["grid_shape"]))),
        ("dtype", summary["dtype"]),
        ("kernel", summary["kernel"]),
        ("iterations", summary["iterations"]),
        ("converged", f"{summary['converged']} ({summary['status']}: {summary['message']})"),
        ("error bound", summary["error_bound"]),
        ("last change", summary["last_change"]),
        ("safe fraction", summary["safe_fraction"]),
        ("constraint fraction", summary["constraint_fraction"]),
        ("safe nodes exiting box", summary["box_exit_fraction"]),
        ("safe nodes on box face", summary["box_face_fraction"]),
        ("seconds", summary["seconds"]),
        ("output", summary["output"]),
    ]))
    return 0


def cmd_plot(args) -> int:
    from .artifacts import load_solution
    from .plotting import plot_solutions
    from .safeio import check_output

    check_output(Path(args.out or "reports") / "slice.png")
    sols = [load_solution(p) for p in args.solutions]
    names = {s.system.name for s in sols}
    if len(names) > 1:
        raise UsageError(f"solutions are of different systems ({', '.join(sorted(names))}); plot them separately")
    if len({s.grid for s in sols}) > 1:
        raise UsageError("solutions are on different grids; plot them separately")
    paths = plot_solutions(sols, args.out or f"reports/{sols[0].system.name}")
    if args.format == "json":
        print(dumps({"figures": [str(p) for p in paths]}))
    else:
        print("\n".join(str(p) for p in paths))
    return 0




def _check_trainable(name: str) -> None:
    from .systems import get_system, trainable

    if get_system(name).env_id is None:
        raise UsageError(f"cannot train on {name!r}; trainable systems: {', '.join(trainable())}")


def cmd_train(args) -> int:
    import json

    import torch

    from .learning import TrainConfig, save_checkpoint, train
    from .learning.config import RECIPES
    from .safeio import atomic_path, check_output
    from .systems import get_system

    _check_trainable(args.system)
    cfg = TrainConfig(**{**RECIPES[args.recipe], **field_values(args, TrainConfig)})
    label = args.recipe if cfg.filter == "lrsf" else cfg.filter
    out = check_output(args.out or f"reports/train/{args.system}_{label}_seed{cfg.seed}.safetensors")
    check_output(out.with_suffix(".jsonl"))
    torch.set_num_threads(cfg.torch_threads)
    with Bar("train", total=cfg.episodes, unit="episode") as bar:
        failures = [0]

        def progress(rec):
            failures[0] += bool(rec["failed"])
            bar.set(rec["episode"] + 1, **{"return": f"{rec['return']:.0f}", "failures": failures[0],
                                           "shield": f"{rec['shield_rate']:.2f}"})

        res = train(args.system, cfg, progress=progress if bar.show else None)
    summary = res.summary()
    save_checkpoint(res.agent, get_system(args.system), cfg, out, threshold_choice=res.threshold_choice,
                    extra={"recipe": args.recipe,
                           "training_summary": {k: v for k, v in summary.items() if k != "returns"}})
    log_path = out.with_suffix(".jsonl")
    with atomic_path(log_path) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in res.log))
    summary.update({"checkpoint": str(out), "log": str(log_path)})
    if args.format == "json":
        print(dumps(summary))
        return 0
    print(_table([
        ("system", summary["system"]), ("filter", summary["filter"]), ("seed", summary["seed"]),
        ("episodes", summary["episodes"]), ("env steps", summary["env_steps"]),
        ("mean return", summary["mean_return"]), ("mean return, first 10", summary["mean_return_first10"]),
        ("mean return, last 10", summary["mean_return_last10"]), ("failures", summary["failures"]),
        ("shield rate", summary["shield_rate"]), ("final gamma_safety", summary["gamma_safety_final"]),
        ("threshold", f"{summary['threshold']:.6g} ({summary['threshold_choice']['rule']})"),
        ("seconds", summary["seconds"]),
        ("env steps / s", summary["steps_per_second"]), ("checkpoint", summary["checkpoint"]),
        ("log", summary["log"]),
    ]))
    return 0


def cmd_export(args) -> int:
    from .learning.export import export_onnx

    out = export_onnx(args.model, args.onnx)
    if args.format == "json":
        print(dumps({"onnx": str(out)}))
    else:
        print(f"wrote {out}")
    return 0


def cmd_experiment(args) -> int:
    from .learning import TrainConfig
    from .learning.experiment import CONFIGS, analyse, run_experiment, write_report
    from .safeio import check_output

    _check_trainable(args.system)
    configs = tuple(c.strip() for c in args.configs.split(",")) if args.configs else tuple(CONFIGS)
    if any(c not in CONFIGS for c in configs):
        raise UsageError(f"--configs {args.configs!r}: choose from {', '.join(CONFIGS)}")
    if args.quick:  # a smoke run of the whole pipeline (the test suite runs it)
        args.seeds, args.episodes, args.rollouts = 2, 3, 4
        base = TrainConfig(learning_starts=20, batch_size=16, monitor_samples=60, threshold_samples=60)
        eval_samples, grid = 60, False
    else:
        base, eval_samples, grid = TrainConfig(), 2000, not args.no_grid_baseline
    if args.seeds < 2:
        raise UsageError(f"--seeds {args.seeds}: need at least 2 seeds for an interval")
    if args.episodes < 1 or args.rollouts < 1:
        raise UsageError("--episodes and --rollouts must be >= 1")
    out_dir = Path(args.out or f"reports/experiment_{args.system}")
    check_output(out_dir / "experiment.md", param="out")
    with Bar("experiment", total=len(configs) * args.seeds, unit="run") as bar:
        exp = run_experiment(args.system, args.seeds, args.episodes, workers=args.workers, base=base,
                             configs=configs, rollouts=args.rollouts, grid_baseline=grid, eval_samples=eval_samples,
                             progress=(lambda d, t: bar.set(d, total=t)) if bar.show else None)
    analysis = analyse(exp)
    command = args.command_line
    paths = write_report(analysis, out_dir, command)
    brief = {f: {k: v for k, v in a.items() if isinstance(v, dict) and "mean" in v}
             for f, a in analysis["agents"].items()}
    result = {"system": args.system, "seeds": args.seeds, "episodes": args.episodes, "agents": brief,
              "grid_baseline": analysis.get("grid_baseline"), "outputs": [str(p) for p in paths]}
    if args.format == "json":
        print(dumps(result))
    else:
        for f, a in brief.items():
            print(f"[{f}] " + ", ".join(f"{k} {v['mean']:.3g} [{v['lo']:.3g}, {v['hi']:.3g}]" for k, v in a.items()))
        print("\n".join(str(p) for p in paths))
    return 0


def cmd_audit(args) -> int:
    import math

    import torch

    from .audit import audit, certified_sample, load_truths
    from .critics import load_critic
    from .grid import Grid
    from .report import check_report_folder, write_audit_report
    from .systems import get_system

    if args.rollouts < 0 or args.samples < 1:
        raise UsageError("--rollouts must be >= 0 and --samples >= 1")
    if args.threshold is not None and not math.isfinite(args.threshold):
        raise UsageError(f"--threshold {args.threshold} is not a finite number")
    torch.set_num_threads(1)  # small networks: one thread is much faster
    critic = load_critic(args.model, args.system, args.gamma, trust_model=args.trust_model)
    if args.threshold is not None:
        critic.threshold = float(args.threshold)
    system = get_system(critic.system_name)
    report_dir = Path(args.report or f"reports/audit_{system.name}")
    check_report_folder(report_dir)  # before the work, not after it
    grid = None if args.solution else Grid.for_system(system, parse_grid(args.grid))

    def announce(path):
        print(f"hjverify: no cached result at {path}; computing it now", file=sys.stderr)

    discounted, undiscounted = load_truths(system, critic.gamma, grid, args.solution, args.solution_inf,
                                           on_solve=announce, allow_unconverged=args.allow_unconverged)
    cert = certified_sample(system, args.samples, args.seed, on_certify=announce)
    rep = audit(critic, discounted, undiscounted, cert, rollouts=args.rollouts, seed=args.seed,
                allow_unconverged=args.allow_unconverged)
    report = write_audit_report(rep, report_dir, args.command_line)
    if args.format == "json":
        print(dumps({**rep.to_json(), "report": str(report)}))
        return 0
    c = rep.certified

    def interval(d):
        return f"[{100 * d['lower']:.2f} %, {100 * d['upper']:.2f} %]"

    rows = [("system", rep.system), ("gamma", rep.gamma), ("threshold", rep.threshold),
            ("certified states", f"{c['n']} ({c['safe']} safe, {c['unsafe']} unsafe, {c['undecided']} undecided)"),
            ("false-safe rate (certified)", interval(c["false_safe_rate"])),
            ("false-unsafe rate (certified)", interval(c["false_unsafe_rate"]))]
    for row in (rep.closed_loop or {}).get("rows", []):
        rows.append((f"closed loop: {row['filter']}, {row['starts']}, {row['nominal']}",
                     f"{row['failures']}/{row['episodes']} failed, shield rate {100 * row['shield_rate']:.1f} %"))
    rows += [("Bellman residual", rep.contraction["bellman_residual"]),
             ("error bound r/(1-gamma)", rep.contraction["error_bound"]), ("report", str(report))]
    print(_table(rows))
    return 0


def _horizon(text: str):
    if text is None:
        return "default"
    if text.lower() in ("inf", "infinity", "forever"):
        return None
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"--horizon {text!r} is not a number of steps or inf") from None


def cmd_certify(args) -> int:

    from .artifacts import save_certificate
    from .certify import CertifySettings, certify, sample_states
    from .systems import get_system

    system = get_system(args.system)
    if (args.states is None) == (args.samples is None):
        raise UsageError("give either --states FILE.npy or --samples N")
    if args.states is not None:
        from .artifacts import load_states

        states = load_states(args.states)
        label = f"states-{__import__('pathlib').Path(args.states).stem}"
    else:
        states = sample_states(system, args.samples, args.seed)
        label = f"samples{args.samples}_seed{args.seed}"
    horizon = _horizon(args.horizon)
    settings = CertifySettings(**({"frontier": args.frontier} if args.frontier else {}))
    out = args.out
    if out is None:
        from .certify.core import resolve_horizon

        h = resolve_horizon(system, horizon)
        out = f"certificates/{system.name}_h{'inf' if h is None else h}_{label}.npz"
    from .safeio import check_output

    out = check_output(out)
    with Bar("certify", total=len(states), unit="state") as bar:
        def progress(stage, n_open):
            bar.set(len(states) - n_open, stage=stage, undecided=n_open)

        cert = certify(system, states, horizon, settings, progress=progress if bar.show else None)
    save_certificate(cert, out)
    summary = {**cert.summary(), "output": str(out)}
    if args.format == "json":
        print(dumps(summary))
        return 0
    print(_table([("system", summary["system"]), ("horizon", "inf" if cert.horizon is None else cert.horizon),
                  ("states", summary["n"]), ("safe (witness)", summary["safe"]),
                  ("unsafe (refuted)", summary["unsafe"]), ("undecided", summary["undecided"]),
                  ("seconds", summary["seconds"]), ("states / s", summary["states_per_second"]),
                  *[(f"  by {k}", v) for k, v in summary["decided_by"].items()], ("output", summary["output"])]))
    return 0


def cmd_validate(args) -> int:
    from .artifacts import load_solution
    from .certify.validate import validate

    sol = load_solution(args.solution)
    cert = None
    if args.certificate:
        from .artifacts import load_certificate

        cert = load_certificate(args.certificate)
    res = validate(sol, args.samples, _horizon(args.horizon), args.seed, certificate=cert)
    if args.format == "json":
        print(dumps(res))
        return 0
    rows = [("solution", args.solution), ("horizon", "inf" if res["horizon"] is None else res["horizon"]),
            ("samples", res["samples"])]
    for name in ("positive", "nonpositive"):
        part = res[name]
        rows.append((f"V {'> 0' if name == 'positive' else '<= 0'}", f"{part['n']} states"))
        for key in ("certified_safe", "certified_unsafe", "undecided"):
            c = part[key]
            rows.append((f"  {key.replace('_', ' ')}", f"{100 * c['share']:.1f} % [{100 * c['ci95'][0]:.1f}, "
                                                       f"{100 * c['ci95'][1]:.1f}]"))
    rows.append(("seconds", res["seconds"]))
    print(_table(rows))
    return 0


def cmd_bench(args) -> int:
    from .bench import bench_systems, format_table, run_bench

    for name in args.systems:
        if name not in bench_systems():
            raise UsageError(f"no benchmark grids for {name!r}; choose from {', '.join(bench_systems())}")
    show = enabled()

    def progress(row):
        if show:
            print(f"{row['system']} {row['grid']}: {row['speedup']:.2f}x", file=sys.stderr)

    if args.certify or args.shield or args.cells:
        return _bench_certified(args)
    if args.train:
        return _bench_training(args)
    res = run_bench(args.systems or None, quick=args.quick, progress=progress)
    if args.format == "json":
        print(dumps(res))
    else:
        m = res["machine"]
        dev = res.get("device_bandwidth_gb_s")
        print(f"machine: {m['cpus']} CPUs ({m['numba_threads']} threads for the compiled kernels), {m['processor']}, "
              f"{m['platform']}, jax {m['jax']} on {m['device']}; memory floor at {res['bandwidth_gb_s']:.1f} GB/s "
              "(host)" + (f", {dev:.0f} GB/s (device)" if dev else ""))
        print(format_table(res))
    return 0


def _bench_training(args) -> int:
    from .bench import bench_training, machine

    names = args.systems or ["cartpole"]
    out = {"machine": machine(), "training": [bench_training(n, args.train) for n in names]}
    if args.format == "json":
        print(dumps(out))
        return 0
    print("| system | episodes x seeds | updates | env steps/s | speed-up | mean return per seed | failures per seed |")
    print("|---|---|---|---|---|---|---|")
    for t in out["training"]:
        for u in ("torch", "numpy"):
            rows = [r for r in t["rows"] if r["updates"] == u]
            returns = ", ".join(f"{r['mean_return']:.1f}" for r in rows)
            failures = ", ".join(str(r["failures"]) for r in rows)
            speedup = t["speedup"] if u == "numpy" else 1.0
            print(f"| {t['system']} | {t['episodes']} x {t['seeds']} | {u} | {t['steps_per_second'][u]:.0f} | "
                  f"{speedup:.2f}x | {returns} | {failures} |")
    return 0


def _bench_certified(args) -> int:
    from .bench import bench_cells, bench_certify, bench_shield, machine
    from .systems import get_system, trainable

    names = args.systems or ["cartpole", "kart", "double-integrator"]
    out = {"machine": machine(), "certify": [], "shield": [], "cells": []}
    for name in names if args.cells else []:
        out["cells"].append(bench_cells(name))
    for name in names if args.certify else []:
        for horizon in ("default", None) if get_system(name).episode_steps else (None,):
            out["certify"].append(bench_certify(name, args.certify, horizon))
    for name in [n for n in names if n in trainable()] if args.shield else []:
        out["shield"].append(bench_shield(name, args.shield))
    if args.format == "json":
        print(dumps(out))
        return 0
    if out["certify"]:
        print("| system | horizon | states | safe | unsafe | undecided | states/s |")
        print("|---|---|---|---|---|---|---|")
        for r in out["certify"]:
            print(f"| {r['system']} | {'inf' if r['horizon'] is None else r['horizon']} | {r['n']} | {r['safe']} | "
                  f"{r['unsafe']} | {r['undecided']} ({100 * r['undecided_fraction']:.2f} %) | "
                  f"{r['states_per_second']:.0f} |")
    if out["cells"]:
        print("| system | cells | actions | images s | kernels s | inner / outer iterations | invariant | removed |")
        print("|---|---|---|---|---|---|---|---|")
        for r in out["cells"]:
            print(f"| {r['system']} | {'x'.join(map(str, r['cells']))} | {r['actions']} | {r['image_seconds']:.1f} | "
                  f"{r['kernel_seconds']:.1f} | {r['inner_iterations']} / {r['outer_iterations']} | "
                  f"{100 * r['invariant_fraction']:.1f} % | {100 * r['outer_removed_fraction']:.1f} % |")
    if out["shield"]:
        print("| environment | episodes | certified starts | failures | shield rate | µs / step |")
        print("|---|---|---|---|---|---|")
        for r in out["shield"]:
            print(f"| {r['system']} | {r['episodes']} | {r['certified_starts']} | {r['failures']} | "
                  f"{100 * r['shield_rate']:.1f} % | {r['us_per_step']:.0f} |")
    return 0


# ---------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .learning import TrainConfig
    from .solver import SolverSettings

    p = Parser(
        prog="hjverify",
        description="Hamilton-Jacobi reachability ground truth and verification of learned safety critics.",
    )
    p.add_argument("--version", action="version", version=f"hjverify {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def command(name, func, help):
        s = sub.add_parser(name, help=help)  # a Parser too (argparse uses the parent's class)
        s.set_defaults(func=func, subparser=s)
        return s

    def fmt(s):
        s.add_argument("--format", choices=("text", "json"), default="text", help="output format on stdout")

    s = command("solve", cmd_solve, "grid value iteration for a system's safety value function")
    s.add_argument("system", help="system name (cartpole, double-integrator, kart)")
    s.add_argument("--grid", default=None, help="nodes per axis: N, or N1,N2,... (default: the system's)")
    add_field_options(s, SolverSettings, SOLVE_FIELDS)
    s.add_argument("--out", default=None, help="output .npz (default: grids/<system>_gamma<γ>_<grid>.npz)")
    fmt(s)

    s = command("plot", cmd_plot, "PNG slices of the safe set of one or more solutions")
    s.add_argument("solutions", nargs="+", help="solution .npz files of one system and grid (e.g. γ=0.99 and γ=1)")
    s.add_argument("--out", default=None, help="output folder (default: reports/<system>)")
    fmt(s)

    s = command("train", cmd_train, "discrete SAC with a safety critic and a least-restrictive filter")
    s.add_argument("system", help="cartpole or kart")
    from .learning.config import RECIPES

    s.add_argument("--recipe", choices=tuple(RECIPES), default="annealed",
                   help="named configuration: annealed (γ annealed 0.9 → 0.999, certified threshold; the "
                        "recommended one) or paper (γ = 0.99, threshold 0); options given override it "
                        "(default: annealed)")
    add_field_options(s, TrainConfig, TRAIN_FIELDS)
    s.add_argument("--out", default=None, help="checkpoint path (default reports/train/<system>_<recipe, or the filter if not lrsf>_seed<S>"
                        ".safetensors)")
    fmt(s)

    s = command("export", cmd_export, "write a checkpoint's safety critic as ONNX ([N, d] float32 -> [N, A])")
    s.add_argument("model", help="hjverify checkpoint (.safetensors or .pt)")
    s.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
    fmt(s)

    s = command("experiment", cmd_experiment, "SAC, the paper's filter, the annealed filter and the shield over "
                                              "seeds, with bootstrap intervals")
    s.add_argument("system", help="cartpole or kart")
    s.add_argument("--seeds", type=int, default=10, help="seeds per configuration (default: 10)")
    s.add_argument("--configs", default=None, help="comma-separated subset of sac,paper,annealed,shield (default: all)")
    s.add_argument("--rollouts", type=int, default=100,
                   help="closed-loop episodes per start kind and run (default: 100)")
    s.add_argument("--no-grid-baseline", action="store_true",
                   help="skip the exact grid critic's closed loop (it needs the V_γ solve at the annealed γ)")
    s.add_argument("--quick", action="store_true", help="a smoke run: 2 seeds x 3 episodes, small samples")
    s.add_argument("--episodes", type=int, default=100, help="training episodes per run (default: 100)")
    s.add_argument("--workers", type=int, default=2, help="parallel training processes (default: 2)")
    s.add_argument("--out", default=None, help="output folder (default reports/experiment_<system>)")
    fmt(s)

    s = command("audit", cmd_audit, "measure a learned safety critic against the grid ground truth")
    s.add_argument("model", help="hjverify checkpoint (.safetensors, .pt) or ONNX critic (.onnx); TorchScript and "
                                 ".pt2 only with --trust-model")
    s.add_argument("--system", default=None, help="system of a foreign critic (checkpoints know theirs)")
    s.add_argument("--gamma", type=finite_float, default=None, help="discount of a foreign critic")
    s.add_argument("--solution", default=None, help="V_gamma solution .npz (default: cached under grids/ or solved)")
    s.add_argument("--solution-inf", "--solution-undiscounted", dest="solution_inf", default=None,
                   help="undiscounted (gamma = 1) solution .npz on the same grid")
    s.add_argument("--grid", default=None, help="grid for solutions computed on the fly")
    s.add_argument("--samples", type=int, default=20000,
                   help="certified states inside the constraint set for the certified rates (default: 20000)")
    s.add_argument("--rollouts", type=int, default=100, help="closed-loop episodes per row (default: 100)")
    s.add_argument("--threshold", type=finite_float, default=None,
                   help="the critic's safety threshold (default: the checkpoint's, 0 for a foreign critic)")
    s.add_argument("--allow-unconverged", action="store_true",
                   help="use truths that did not converge (the JSON and the report say so)")
    s.add_argument("--seed", type=seed_int, default=0)
    s.add_argument("--report", default=None, help="report folder (default reports/audit_<system>)")
    s.add_argument("--trust-model", action="store_true",
                   help="load TorchScript / torch.export critics, which run the code they carry (only for files "
                        "you trust; ONNX and hjverify checkpoints never need this)")
    fmt(s)

    s = command("certify", cmd_certify, "proven per-state verdicts: safe (witness), unsafe (refutation), undecided")
    s.add_argument("system", help="system name")
    s.add_argument("--states", default=None, help="states to certify: a .npy file of shape [N, state_dim]")
    s.add_argument("--samples", type=int, default=None, help="or: N states uniform in the system's domain")
    s.add_argument("--seed", type=seed_int, default=0, help="seed of --samples (default: 0)")
    s.add_argument("--horizon", default=None, help="steps to stay safe, or inf (default: the episode length)")
    s.add_argument("--frontier", type=int, default=None, help="boxes per state in the interval enumeration")
    s.add_argument("--out", default=None, help="output .npz (default certificates/<system>_h<H>_<states>.npz)")
    fmt(s)

    s = command("validate", cmd_validate, "measure a value grid against certified verdicts")
    s.add_argument("solution", help="solution .npz")
    s.add_argument("--samples", type=int, default=1000, help="uniform states to certify (default: 1000)")
    s.add_argument("--horizon", default=None, help="steps, or inf (default: the solution's, else the episode's)")
    s.add_argument("--seed", type=seed_int, default=0)
    s.add_argument("--certificate", default=None,
                   help="use the states and verdicts of this certificate instead of certifying new samples")
    fmt(s)

    s = command("bench", cmd_bench, "sweep speed of the fast kernels against the straightforward gather")
    s.add_argument("systems", nargs="*", help="systems to benchmark (default: all)")
    s.add_argument("--quick", action="store_true", help="smallest grid of each system, timing only")
    s.add_argument("--certify", type=int, default=0, metavar="N",
                   help="instead: certify N benchmark states per system (episode horizon and inf)")
    s.add_argument("--train", type=int, default=0, metavar="EPISODES",
                   help="instead: training speed, numpy updates against the torch reference (2 seeds each)")
    s.add_argument("--shield", type=int, default=0, metavar="EPISODES",
                   help="instead: run the shield for EPISODES episodes with a random nominal policy")
    s.add_argument("--cells", action="store_true",
                   help="instead: build each system's inner and outer cell kernels from scratch, timed")
    fmt(s)
    return p


def _flag(subparser, param: str | None) -> str | None:
    """The option of ``subparser`` that sets ``param`` (an API name), if it has one."""
    for action in getattr(subparser, "_actions", []):
        if param and action.dest == param and action.option_strings:
            return action.option_strings[0]
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a one-line usage error (already printed)
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    args.command_line = "hjverify " + shlex.join(argv)
    from .safeio import Terminated, interrupts_at_safe_points

    try:
        with interrupts_at_safe_points():
            return int(args.func(args) or 0)
    except HjverifyError as exc:
        flag = _flag(args.subparser, exc.param)
        where = f" ({flag})" if flag and flag not in str(exc) else ""
        message = " ".join(str(exc).split())  # one line, whatever the message held
        print(f"hjverify {args.command}: error: {message}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hjverify {args.command}: interrupted; no partial output was written", file=sys.stderr)
        return 130
    except Terminated:
        print(f"hjverify {args.command}: terminated; no partial output was written", file=sys.stderr)
        return 143


if __name__ == "__main__":
    sys.exit(main())
