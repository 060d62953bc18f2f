"""Command line: thin commands over library calls. Data on stdout, progress and errors on stderr.

Options come from the fields of the settings dataclasses (:func:`hjverify.options.add_field_options`), default
paths from :mod:`hjverify.cache`, and every result renders itself (``rows()``); this module only translates.
Library errors (:class:`~hjverify.errors.HjverifyError`) become one line on stderr and exit status 2, in
:func:`main`. The commands that need torch or JAX import their modules when they run, so ``--help`` and a usage
error answer at once.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from . import __version__, bench
from . import horizon as hz
from ._json import dumps
from .agent.config import RECIPES, TrainConfig
from .cache import (
    DiskCache,
    default_certificate_path,
    default_checkpoint_path,
    default_experiment_dir,
    default_plot_dir,
    default_report_dir,
    default_solution_path,
)
from .certify import CertifySettings, certify_states, sample_states, validate
from .certify.validate import validation_rows
from .errors import HjverifyError
from .evaluate.audit import AuditSettings, run_audit
from .evaluate.critics import load_critic
from .evaluate.report import check_report_folder, write_audit_report
from .io import load_certificate, load_solution, load_states, save_certificate, save_solution
from .learning.settings import ExperimentSettings
from .options import (
    Parser,
    UsageError,
    add_field_options,
    field_values,
    finite_float,
    flag_for,
    json_object,
    parse_grid,
    seed_int,
    table,
)
from .plotting import plot_solutions
from .progress import Bar, SolveProgress, enabled
from .safeio import Terminated, check_output, interrupts_at_safe_points
from .solving import SolverSettings, solve
from .solving.grid import Grid
from .systems import available, get_system, system_class, trainable


def _emit(args, data: dict, rows) -> int:
    """Print a command's result: ``data`` as JSON (``--format json``) or ``rows`` as an aligned table."""
    print(dumps(data) if args.format == "json" else table(rows))
    return 0


def _announce(path) -> None:
    print(f"hjverify: no cached result at {path}; computing it now", file=sys.stderr)


def _trainable(name: str):
    system = get_system(name)
    if system.env_id is None:
        raise UsageError(f"cannot train on {name!r}; trainable systems: {', '.join(trainable())}")
    return system


# ---------------------------------------------------------------------------------------------------------
# Commands


def cmd_solve(args) -> int:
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
    return _emit(args, {**sol.summary(), "output": str(out)}, [*sol.rows(), ("output", str(out))])


def _register_system(args) -> None:  # --system module:Class: so files made for the user's system load
    if getattr(args, "system", None):
        system_class(args.system)


def cmd_plot(args) -> int:
    _register_system(args)
    check_output(Path(args.out or "reports") / "slice.png")
    sols = [load_solution(p) for p in args.solutions]
    paths = plot_solutions(sols, args.out or default_plot_dir(sols[0].system.name))
    return _emit(args, {"figures": [str(p) for p in paths]}, [("figure", str(p)) for p in paths])


def cmd_train(args) -> int:
    import torch

    from .agent.checkpoint import save_checkpoint
    from .learning.train import train

    system = _trainable(args.system)
    cfg = TrainConfig(**{**RECIPES[args.recipe], **field_values(args, TrainConfig)})
    out = check_output(args.out or default_checkpoint_path(system.name, args.recipe if cfg.filter == "lrsf"
                                                           else cfg.filter, cfg.seed))
    log_path = check_output(out.with_suffix(".jsonl"))
    torch.set_num_threads(cfg.torch_threads)
    with Bar("train", total=cfg.episodes, unit="episode") as bar:
        failures = [0]

        def progress(rec):
            failures[0] += bool(rec["failed"])
            bar.set(rec["episode"] + 1, **{"return": f"{rec['return']:.0f}", "failures": failures[0],
                                           "shield": f"{rec['shield_rate']:.2f}"})

        res = train(system, cfg, progress=progress if bar.show else None)
    summary = res.summary()
    save_checkpoint(res.agent, system, cfg, out, threshold_choice=res.threshold_choice,
                    extra={"recipe": args.recipe,
                           "training_summary": {k: v for k, v in summary.items() if k != "returns"}})
    res.write_log(log_path)
    files = {"checkpoint": str(out), "log": str(log_path)}
    return _emit(args, {**summary, **files}, [*res.rows(), *files.items()])


def cmd_export(args) -> int:
    from .agent.export import export_onnx

    _register_system(args)
    out = export_onnx(args.model, args.onnx)
    return _emit(args, {"onnx": str(out)}, [("wrote", str(out))])


def cmd_experiment(args) -> int:
    from .learning.experiment import analyse, run_experiment, summary, write_report

    _trainable(args.system)
    settings = ExperimentSettings(**field_values(args, ExperimentSettings))
    out_dir = Path(args.out or default_experiment_dir(args.system))
    check_output(out_dir / "experiment.md", param="out")
    runs = len(settings.configs) * settings.resolved()[0].seeds
    with Bar("experiment", total=runs, unit="run") as bar:
        exp = run_experiment(args.system, settings, progress=(lambda d, t: bar.set(d, total=t)) if bar.show else None)
    analysis = analyse(exp)
    paths = write_report(analysis, out_dir, args.command_line)
    return _emit(args, *summary(analysis, paths))


def cmd_audit(args) -> int:
    import torch

    torch.set_num_threads(1)  # small networks: one thread is much faster
    settings = AuditSettings(**field_values(args, AuditSettings))
    critic = load_critic(args.model, args.system, args.gamma, trust_model=args.trust_model, params=args.system_params)
    if args.threshold is not None:
        critic.threshold = float(args.threshold)
    report_dir = Path(args.report or default_report_dir(critic.system.name))
    check_report_folder(report_dir)  # before the work, not after it
    grid = None if args.solution else Grid.for_system(critic.system, parse_grid(args.grid))
    rep = run_audit(critic, settings, grid=grid, discounted_path=args.solution, undiscounted_path=args.solution_inf,
                    cache=DiskCache(on_compute=_announce))
    report = write_audit_report(rep, report_dir, args.command_line)
    return _emit(args, {**rep.to_json(), "report": str(report)}, [*rep.rows(), ("report", str(report))])


def cmd_certify(args) -> int:
    system = get_system(args.system)
    if (args.states is None) == (args.samples is None):
        raise UsageError("give either --states FILE.npy or --samples N")
    if args.states is not None:
        states, label = load_states(args.states), f"states-{Path(args.states).stem}"
    else:
        states, label = sample_states(system, args.samples, args.seed), f"samples{args.samples}_seed{args.seed}"
    horizon = hz.parse(args.horizon)
    settings = CertifySettings(**field_values(args, CertifySettings))
    out = check_output(args.out or default_certificate_path(system.name, hz.resolve(horizon, system), label))
    with Bar("certify", total=len(states), unit="state") as bar:
        def progress(stage, n_open):
            bar.set(len(states) - n_open, stage=stage, undecided=n_open)

        cert = certify_states(system, states, horizon, settings, resources=DiskCache(),
                              progress=progress if bar.show else None)
    save_certificate(cert, out)
    return _emit(args, {**cert.summary(), "output": str(out)}, [*cert.rows(), ("output", str(out))])


def cmd_validate(args) -> int:
    _register_system(args)
    sol = load_solution(args.solution)
    cert = load_certificate(args.certificate, DiskCache(), recheck=args.recheck) if args.certificate else None
    res = validate(sol, args.samples, hz.parse(args.horizon), args.seed, certificate=cert, resources=DiskCache())
    return _emit(args, res, validation_rows(res, args.solution))


def cmd_bench(args) -> int:
    settings = bench.BenchSettings(**field_values(args, bench.BenchSettings))
    show = enabled()  # a line per grid on a terminal

    def progress(row):
        if show:
            print(f"{row['system']} {row['grid']}: {row['speedup']:.2f}x", file=sys.stderr)

    res = bench.run(args.systems, settings, progress)
    print(dumps(res) if args.format == "json" else bench.format_result(res))
    return 0


# ---------------------------------------------------------------------------------------------------------
# The parser


def _system_help() -> str:
    return f"system: {', '.join(available())}, or module:Class of your own System subclass"


def _system_option(s) -> None:
    s.add_argument("--system", metavar="MODULE:CLASS", help="your own system, for files made for it (registered "
                                                             "before they are read)")


def _add_model_commands(command) -> None:
    s = command("train", cmd_train, "discrete SAC with a safety critic and a least-restrictive filter")
    s.add_argument("system", help=f"a system with an environment ({', '.join(trainable())})")
    s.add_argument("--recipe", choices=tuple(RECIPES), default="annealed",
                   help="named configuration: annealed (γ annealed 0.9 → 0.999, certified threshold; the "
                        "recommended one) or paper (γ = 0.99, threshold 0); options given override it "
                        "(default: annealed)")
    add_field_options(s, TrainConfig)
    s.add_argument("--out", help="checkpoint path (default reports/train/<system>_<recipe, or the filter if not "
                                 "lrsf>_seed<S>.safetensors)")
    s = command("export", cmd_export, "write a checkpoint's safety critic as ONNX ([N, d] float32 -> [N, A])")
    s.add_argument("model", help="hjverify checkpoint (.safetensors or .pt)")
    s.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
    _system_option(s)


def _add_audit(command) -> None:
    s = command("audit", cmd_audit, "measure a learned safety critic against certified truth and the grid values")
    s.add_argument("model", help="hjverify checkpoint (.safetensors, .pt) or ONNX critic (.onnx); TorchScript and "
                                 ".pt2 only with --trust-model")
    s.add_argument("--system", help="system of a foreign critic (checkpoints know theirs)")
    s.add_argument("--gamma", type=finite_float, help="discount of a foreign critic")
    s.add_argument("--system-params", type=json_object, help="the system's parameters as JSON, when not its defaults")
    s.add_argument("--solution", help="V_gamma solution .npz (default: cached under grids/ or solved)")
    s.add_argument("--solution-inf", "--solution-undiscounted", dest="solution_inf",
                   help="undiscounted (gamma = 1) solution .npz on the same grid")
    s.add_argument("--grid", help="grid for solutions computed on the fly")
    s.add_argument("--threshold", type=finite_float,
                   help="the critic's safety threshold (default: the checkpoint's, 0 for a foreign critic)")
    add_field_options(s, AuditSettings)
    s.add_argument("--report", help="report folder (default reports/audit_<system>)")
    s.add_argument("--trust-model", action="store_true",
                   help="load TorchScript / torch.export critics, which run the code they carry (only for files "
                        "you trust; ONNX and hjverify checkpoints never need this)")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="hjverify", description="Hamilton-Jacobi reachability ground truth and verification of "
                                            "learned safety critics.")
    p.add_argument("--version", action="version", version=f"hjverify {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def command(name, func, help):
        s = sub.add_parser(name, help=help)  # a Parser too (argparse uses the parent's class)
        s.set_defaults(func=func, subparser=s)
        s.add_argument("--format", choices=("text", "json"), default="text", help="output format on stdout")
        return s

    s = command("solve", cmd_solve, "grid value iteration for a system's safety value function")
    s.add_argument("system", help=_system_help())
    s.add_argument("--grid", help="nodes per axis: N, or N1,N2,... (default: the system's)")
    add_field_options(s, SolverSettings)
    s.add_argument("--out", help="output .npz (default: grids/<system>_gamma<γ>_<grid>.npz)")
    s = command("plot", cmd_plot, "PNG slices of the safe set of one or more solutions")
    s.add_argument("solutions", nargs="+", help="solution .npz files of one system and grid (e.g. γ=0.99 and γ=1)")
    s.add_argument("--out", help="output folder (default: reports/<system>)")
    _system_option(s)
    _add_model_commands(command)
    s = command("experiment", cmd_experiment, "SAC, the paper's filter, the annealed filter and the shield over "
                                              "seeds, with bootstrap intervals")
    s.add_argument("system", help=f"a system with an environment ({', '.join(trainable())})")
    add_field_options(s, ExperimentSettings)
    s.add_argument("--out", help="output folder (default reports/experiment_<system>)")
    _add_audit(command)
    s = command("certify", cmd_certify, "proven per-state verdicts: safe (witness), unsafe (refutation), undecided")
    s.add_argument("system", help=_system_help())
    s.add_argument("--states", help="states to certify: a .npy file of shape [N, state_dim]")
    s.add_argument("--samples", type=int, help="or: N states uniform in the system's domain")
    s.add_argument("--seed", type=seed_int, default=0, help="seed of --samples (default: 0)")
    s.add_argument("--horizon", help="steps to stay safe, inf, or episode (default: the episode length)")
    add_field_options(s, CertifySettings)
    s.add_argument("--out", help="output .npz (default certificates/<system>_h<H>_<states>.npz)")
    s = command("validate", cmd_validate, "measure a value grid against certified verdicts")
    s.add_argument("solution", help="solution .npz")
    s.add_argument("--samples", type=int, default=1000, help="uniform states to certify (default: 1000)")
    s.add_argument("--horizon", help="steps, inf, or episode (default: the solution's, else the episode's)")
    s.add_argument("--seed", type=seed_int, default=0)
    s.add_argument("--certificate", help="use the states and verdicts of this certificate instead of certifying "
                   "new samples; before use its witnesses (H = inf: prefixes into the certified invariant set) are "
                   "replayed, and its 'unsafe' verdicts trusted unless --recheck")
    s.add_argument("--recheck", action="store_true", help="re-prove the certificate's 'unsafe' verdicts too")
    _system_option(s)
    s = command("bench", cmd_bench, "sweep speed of the fast kernels against the straightforward gather")
    s.add_argument("systems", nargs="*", help="systems to benchmark (default: all)")
    add_field_options(s, bench.BenchSettings)
    return p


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
    try:
        with interrupts_at_safe_points():
            return int(args.func(args) or 0)
    except HjverifyError as exc:
        flag = flag_for(args.subparser, exc.param)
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
