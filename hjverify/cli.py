"""Command line: thin commands over library calls. Data on stdout, progress and errors on stderr."""

from __future__ import annotations

import argparse
import sys

from ._json import dumps


class UsageError(Exception):
    """Bad input: printed as one line on stderr, exit status 2."""


def _progress_enabled(args) -> bool:
    return getattr(args, "progress", None) is not False and sys.stderr.isatty()


def parse_grid(text: str | None):
    if text is None:
        return None
    try:
        sizes = [int(t) for t in text.split(",")]
    except ValueError:
        raise UsageError(f"--grid {text!r} is not a node count or a comma-separated list of counts") from None
    bad = [n for n in sizes if n < 2]
    if bad:
        raise UsageError(f"--grid {text!r}: every axis needs at least 2 nodes")
    return sizes[0] if len(sizes) == 1 else sizes


def _table(rows: list[tuple[str, object]]) -> str:
    w = max(len(k) for k, _ in rows)
    out = []
    for k, v in rows:
        if isinstance(v, float):
            v = f"{v:.6g}"
        out.append(f"{k:<{w}}  {v}")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------------------


def cmd_solve(args) -> int:
    from .artifacts import check_writable, default_solution_path, save_solution
    from .grid import Grid
    from .solver import SolverSettings, print_progress, solve
    from .systems import get_system

    try:
        system = get_system(args.system)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not (0.0 < args.gamma <= 1.0):
        raise UsageError(f"--gamma {args.gamma} is outside (0, 1]; use e.g. 0.99, or 1 for the undiscounted kernel")
    if args.max_iterations is not None and args.max_iterations < 0:
        raise UsageError(f"--max-iterations {args.max_iterations} is negative")
    try:
        grid = Grid.for_system(system, parse_grid(args.grid))
        kw = dict(gamma=args.gamma, tol=args.tol, dtype=args.dtype)
        if args.max_iterations is not None:
            kw["max_iterations"] = args.max_iterations
        if args.horizon is not None:
            kw["horizon"] = args.horizon
        kw["kernel"] = args.kernel
        kw["devices"] = args.devices
        kw["ordering"] = args.ordering
        settings = SolverSettings(**kw)
        out = args.out or default_solution_path(system.name, args.gamma, grid.shape, horizon=args.horizon)
        out = check_writable(out)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    progress = print_progress if _progress_enabled(args) else None
    try:
        sol = solve(system, grid, settings, progress=progress)
    except (MemoryError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if progress:
        print(file=sys.stderr)
    save_solution(sol, out)
    summary = {**sol.summary(), "output": str(out)}
    if args.format == "json":
        print(dumps(summary))
    else:
        print(
            _table(
                [
                    ("system", summary["system"]),
                    ("gamma", summary["gamma"]),
                    ("grid", "x".join(map(str, summary["grid_shape"]))),
                    ("dtype", summary["dtype"]),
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
                ]
            )
        )
    return 0


def cmd_plot(args) -> int:
    from .artifacts import ArtifactError, load_solution
    from .plotting import plot_solutions

    try:
        sols = [load_solution(p) for p in args.solutions]
    except ArtifactError as exc:
        raise UsageError(str(exc)) from None
    names = {s.system.name for s in sols}
    if len(names) > 1:
        raise UsageError(f"solutions are of different systems ({', '.join(sorted(names))}); plot them separately")
    if len({s.grid for s in sols}) > 1:
        raise UsageError("solutions are on different grids; plot them separately")
    out = args.out or f"reports/{sols[0].system.name}"
    paths = plot_solutions(sols, out)
    if args.format == "json":
        print(dumps({"figures": [str(p) for p in paths]}))
    else:
        print("\n".join(str(p) for p in paths))
    return 0


def _bar(done: int, total: int, extra: str = "") -> None:
    w = 30
    k = int(w * done / max(total, 1))
    print(f"\r[{'#' * k}{'.' * (w - k)}] {done}/{total} {extra}", end="", file=sys.stderr, flush=True)


def _check_trainable(name: str) -> None:
    from .learning.envs import ENV_IDS

    if name not in ENV_IDS:
        raise UsageError(f"cannot train on {name!r}; trainable systems: {', '.join(ENV_IDS)}")


def cmd_train(args) -> int:
    import json as _json

    from .artifacts import atomic_path, check_writable
    from .learning import TrainConfig, save_checkpoint, train
    _check_trainable(args.system)
    try:
        kw = {"seed": args.seed, "filter": args.filter, "gamma_safety": args.gamma_safety}
        if args.episodes is not None:
            kw["episodes"] = args.episodes
        if args.threshold is not None:
            kw["threshold"] = args.threshold
        cfg = TrainConfig(**kw)
        out = check_writable(args.out or f"reports/train/{args.system}_{cfg.filter}_seed{cfg.seed}.pt")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    log_path = out.with_suffix(".jsonl")
    show = _progress_enabled(args)

    def progress(rec):
        if show:
            _bar(rec["episode"] + 1, cfg.episodes, f"return {rec['return']:.0f} shield {rec['shield_rate']:.2f}")

    res = train(args.system, cfg, progress=progress)
    if show:
        print(file=sys.stderr)
    summary = res.summary()
    save_checkpoint(res.agent, _system(args.system), cfg, out, extra={"training_summary": {k: v for k, v in summary.items() if k != "returns"}})
    with atomic_path(log_path) as tmp:
        tmp.write_text("".join(_json.dumps(r) + "\n" for r in res.log))
    summary.update({"checkpoint": str(out), "log": str(log_path)})
    if args.format == "json":
        print(dumps(summary))
    else:
        print(_table([
            ("system", summary["system"]), ("filter", summary["filter"]), ("seed", summary["seed"]),
            ("episodes", summary["episodes"]), ("env steps", summary["env_steps"]),
            ("mean return", summary["mean_return"]), ("mean return, first 10", summary["mean_return_first10"]),
            ("mean return, last 10", summary["mean_return_last10"]), ("failures", summary["failures"]),
            ("shield rate", summary["shield_rate"]), ("seconds", summary["seconds"]),
            ("env steps / s", summary["steps_per_second"]), ("checkpoint", summary["checkpoint"]),
            ("log", summary["log"]),
        ]))
    return 0


def _system(name):
    from .systems import get_system

    return get_system(name)


def cmd_experiment(args) -> int:
    from .learning.experiment import analyse, run_experiment, write_report

    _check_trainable(args.system)
    if args.seeds < 2:
        raise UsageError(f"--seeds {args.seeds}: need at least 2 seeds for an interval")
    if args.episodes < 1:
        raise UsageError(f"--episodes {args.episodes} must be >= 1")
    show = _progress_enabled(args)
    exp = run_experiment(args.system, args.seeds, args.episodes, workers=args.workers,
                         progress=(lambda d, t: _bar(d, t, "runs")) if show else None)
    if show:
        print(file=sys.stderr)
    analysis = analyse(exp)
    command = f"hjverify experiment {args.system} --seeds {args.seeds} --episodes {args.episodes}"
    paths = write_report(analysis, args.out or f"reports/experiment_{args.system}", command)
    brief = {f: {k: v for k, v in a.items() if isinstance(v, dict)} for f, a in analysis["agents"].items()}
    result = {"system": args.system, "seeds": args.seeds, "episodes": args.episodes, "agents": brief,
              "outputs": [str(p) for p in paths]}
    if args.format == "json":
        print(dumps(result))
    else:
        for f, a in brief.items():
            print(f"[{f}] " + ", ".join(f"{k} {v['mean']:.1f} [{v['lo']:.1f}, {v['hi']:.1f}]" for k, v in a.items()))
        print("\n".join(str(p) for p in paths))
    return 0


def ground_truth(system, gamma: float, grid, solution_path=None, horizon=None, announce=True):
    """The solution for (system, γ, grid): ``solution_path``, the cached file under grids/, or a fresh solve."""
    from .artifacts import ArtifactError, default_solution_path, load_solution, save_solution
    from .solver import SolverSettings, solve

    if solution_path:
        try:
            sol = load_solution(solution_path)
        except ArtifactError as exc:
            raise UsageError(str(exc)) from None
        if sol.system.name != system.name:
            raise UsageError(f"--solution {solution_path} is for {sol.system.name!r}, the critic for {system.name!r}")
        return sol
    h = horizon if gamma == 1.0 else None
    path = default_solution_path(system.name, gamma, grid.shape, horizon=h)
    if path.exists():
        try:
            sol = load_solution(path)
            if sol.grid == grid and abs(sol.gamma - gamma) < 1e-12:
                return sol
        except ArtifactError:
            pass
    if announce:
        print(f"hjverify: no cached solution at {path}; solving {system.name} at gamma {gamma:g} now",
              file=sys.stderr)
    sol = solve(system, grid, SolverSettings(gamma=gamma, horizon=h))
    try:
        save_solution(sol, path)
        sol.extra["path"] = str(path)
    except (OSError, ValueError):
        pass
    return sol


def cmd_audit(args) -> int:
    from .audit import audit
    from .critics import CriticError, load_critic
    from .grid import Grid
    from .report import write_audit_report
    from .systems import get_system

    try:
        critic = load_critic(args.model, args.system, args.gamma)
        system = get_system(critic.system_name)
    except (CriticError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    if args.rollouts < 0 or args.samples < 0:
        raise UsageError("--rollouts and --samples must be >= 0")
    if args.solution:
        sol_g = ground_truth(system, critic.gamma, None, args.solution)
        if abs(sol_g.gamma - critic.gamma) > 1e-12:
            raise UsageError(f"--solution has gamma {sol_g.gamma}, the critic {critic.gamma}; give a matching one")
        grid = sol_g.grid
    else:
        grid = Grid.for_system(system, parse_grid(args.grid))
        sol_g = ground_truth(system, critic.gamma, grid)
    if args.solution_inf:
        sol_inf = ground_truth(system, 1.0, None, args.solution_inf)
        if sol_inf.gamma != 1.0 or sol_inf.grid != grid:
            raise UsageError("--solution-inf must be a gamma = 1 solution on the same grid as the V_gamma truth")
    else:
        sol_inf = ground_truth(system, 1.0, grid, horizon=system.horizon)
    try:
        rep = audit(critic, sol_g, sol_inf, samples=args.samples, rollouts=args.rollouts, seed=args.seed)
    except (CriticError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    command = "hjverify audit " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["audit"] else f"hjverify audit {args.model}"
    report_dir = args.report or f"reports/audit_{system.name}"
    report = write_audit_report(rep, critic, sol_g, sol_inf, report_dir, command)
    data = {**rep.to_json(), "report": str(report)}
    if args.format == "json":
        print(dumps(data))
    else:
        rows = [("system", rep.system), ("gamma", rep.gamma), ("grid nodes", rep.n_states)]
        for key, m in (("V_gamma", rep.discounted), ("V_inf", rep.undiscounted)):
            rows += [
                (f"false-safe rate vs {key}", m["false_safe_rate"]),
                (f"false-unsafe rate vs {key}", m["false_unsafe_rate"]),
                (f"tolerant false-safe rate vs {key}", m["tolerant"]["false_safe_rate"]),
                (f"max |value error| vs {key}", m["value_error"]["max_abs"]),
            ]
        rows += [("Bellman residual", rep.contraction["bellman_residual"]),
                 ("error bound r/(1-gamma)", rep.contraction["error_bound"]),
                 ("bound respected", rep.contraction["bound_respected"]),
                 ("certified fraction", rep.contraction["certified_fraction"])]
        if rep.closed_loop:
            cl = rep.closed_loop
            rows += [("closed-loop failures", f"{cl['failures']}/{cl['episodes']}"),
                     ("failure rate 95% upper", cl["failure_rate_upper95"]),
                     ("shield rate", cl["shield_rate"])]
        rows.append(("report", str(report)))
        print(_table(rows))
    return 0


def cmd_bench(args) -> int:
    from .bench import DEFAULT_CASES, format_table, run_bench

    systems = args.systems or None
    for name in systems or []:
        if name not in DEFAULT_CASES:
            raise UsageError(f"no benchmark cases for {name!r}; choose from {', '.join(DEFAULT_CASES)}")
    show = _progress_enabled(args)

    def progress(row):
        if show:
            print(f"{row['system']} {row['grid']}: {row['speedup']:.2f}x", file=sys.stderr)

    res = run_bench(systems, quick=args.quick, progress=progress)
    if args.format == "json":
        print(dumps(res))
    else:
        m = res["machine"]
        print(f"machine: {m['cpus']} CPUs, {m['processor']}, {m['platform']}, jax {m['jax']} on {m['device']}")
        print(format_table(res))
    return 0


# ---------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(
        prog="hjverify",
        description="Hamilton-Jacobi reachability ground truth and verification of learned safety critics.",
    )
    p.add_argument("--version", action="version", version=f"hjverify {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("solve", help="grid value iteration for a system's safety value function")
    s.add_argument("system", help="system name (cartpole, double-integrator, ...)")
    s.add_argument("--gamma", type=float, default=0.99, help="discount in (0, 1]; 1 = undiscounted kernel")
    s.add_argument("--grid", default=None, help="nodes per axis: N, or N1,N2,... (default: the system's)")
    s.add_argument("--tol", type=float, default=1e-4, help="target error bound (γ<1) / accepted change (γ=1)")
    s.add_argument("--max-iterations", type=int, default=None, help="hard cap on sweeps (honoured exactly)")
    s.add_argument("--horizon", type=int, default=None,
                   help="with --gamma 1: the H-step min-over-time value (exactly H sweeps)")
    s.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    s.add_argument("--kernel", choices=("auto", "gather", "fused", "weights", "separable"), default="auto",
                   help="sweep kernel (auto: the fastest for the system)")
    s.add_argument("--devices", type=int, default=1, help="shard the grid across this many JAX devices")
    s.add_argument("--ordering", choices=("jacobi", "gauss-seidel"), default="jacobi",
                   help="sweep ordering (gauss-seidel: in place, block by block along the first axis)")
    s.add_argument("--out", default=None, help="output .npz (default: grids/<system>_gamma<γ>_<grid>.npz)")
    s.add_argument("--format", choices=("text", "json"), default="text", help="summary format on stdout")
    s.set_defaults(func=cmd_solve)

    s = sub.add_parser("plot", help="PNG slices of the safe set of one or more solutions")
    s.add_argument("solutions", nargs="+", help="solution .npz files of one system and grid (e.g. γ=0.99 and γ=1)")
    s.add_argument("--out", default=None, help="output folder (default: reports/<system>)")
    s.add_argument("--format", choices=("text", "json"), default="text")
    s.set_defaults(func=cmd_plot)

    s = sub.add_parser("train", help="discrete SAC with a safety critic and a least-restrictive filter")
    s.add_argument("system", help="cartpole or kart")
    s.add_argument("--episodes", type=int, default=None, help="training episodes (default 100)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--filter", choices=("lrsf", "none"), default="lrsf", help="lrsf (default) or none (baseline)")
    s.add_argument("--gamma-safety", type=float, default=0.99, help="discount of the safety critic, in (0, 1)")
    s.add_argument("--threshold", type=float, default=None, help="filter threshold on Q_safe (default 0)")
    s.add_argument("--out", default=None, help="checkpoint path (default reports/train/<system>_<filter>_seed<S>.pt)")
    s.add_argument("--format", choices=("text", "json"), default="text")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("experiment", help="baseline vs filtered SAC over seeds, with bootstrap intervals")
    s.add_argument("system", help="cartpole or kart")
    s.add_argument("--seeds", type=int, default=5)
    s.add_argument("--episodes", type=int, default=100)
    s.add_argument("--workers", type=int, default=2, help="parallel training processes")
    s.add_argument("--out", default=None, help="output folder (default reports/experiment_<system>)")
    s.add_argument("--format", choices=("text", "json"), default="text")
    s.set_defaults(func=cmd_experiment)

    s = sub.add_parser("audit", help="measure a learned safety critic against the grid ground truth")
    s.add_argument("model", help="hjverify checkpoint (.pt), TorchScript (.pt) or torch.export program (.pt2)")
    s.add_argument("--system", default=None, help="system of a foreign critic (checkpoints know theirs)")
    s.add_argument("--gamma", type=float, default=None, help="discount of a foreign critic")
    s.add_argument("--solution", default=None, help="V_gamma solution .npz (default: cached under grids/ or solved)")
    s.add_argument("--solution-inf", default=None, help="V_inf (gamma = 1) solution .npz on the same grid")
    s.add_argument("--grid", default=None, help="grid for solutions computed on the fly")
    s.add_argument("--samples", type=int, default=0, help="also evaluate N uniform states (interpolated truth)")
    s.add_argument("--rollouts", type=int, default=100, help="closed-loop rollouts from the true safe set")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--report", default=None, help="report folder (default reports/audit_<system>)")
    s.add_argument("--format", choices=("text", "json"), default="text")
    s.set_defaults(func=cmd_audit)

    s = sub.add_parser("bench", help="sweep speed of the fast kernels against the straightforward gather")
    s.add_argument("systems", nargs="*", help="systems to benchmark (default: all)")
    s.add_argument("--quick", action="store_true", help="smallest grid of each system only")
    s.add_argument("--format", choices=("text", "json"), default="text")
    s.set_defaults(func=cmd_bench)
    return p




def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"hjverify {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hjverify {args.command}: interrupted; no partial output was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
