"""The commands: each translates its options into one library call and prints the result.

Every command writes its outputs where :mod:`hjverify.cache` says by default (cached results under ``grids/``,
everything else under ``runs/``), never replaces an existing output without ``--force``, times its stages
(``args.stages``, a :class:`~hjverify.progress.Stages`; JSON ``timing``) and prints data on stdout only.
"""

from __future__ import annotations

import sys
from pathlib import Path

from .. import bench
from .. import horizon as hz
from .._json import dumps
from ..agent.config import RECIPES, TrainConfig
from ..cache import (
    DiskCache,
    default_certificate_path,
    default_checkpoint_path,
    default_experiment_dir,
    default_plot_dir,
    default_report_dir,
    default_solution_path,
)
from ..certify import CertifySettings, certify_states, sample_states, validate
from ..certify.chunks import certify_in_chunks
from ..certify.validation import validation_rows
from ..cluster import connect
from ..errors import CriticError
from ..evaluate.audit import AuditSettings, run_audit
from ..evaluate.critics import load_critic
from ..evaluate.report import check_report_folder, write_audit_report
from ..io import load_certificate, load_solution, load_states, save_certificate, save_solution
from ..learning.settings import ExperimentSettings
from ..options import UsageError, field_values, parse_grid, table
from ..plotting import plot_solutions
from ..progress import Bar, CertifyLines, SolveProgress, announce_compute, enabled
from ..safeio import check_output, fresh_folder, fresh_output, regular_file
from ..solving import SolverSettings, solve
from ..solving.grid import Grid
from ..systems import get_system, system_class, trainable


def emit(args, data: dict, rows) -> int:
    """Print a command's result: ``data`` as JSON (``--format json``, with ``timing``: wall seconds by stage and
    in total) or ``rows`` as an aligned table ending with the same times."""
    timing = args.stages.timing()
    if args.format == "json":
        print(dumps({**data, "timing": timing}))
    else:
        stages = [(f"seconds: {k}", v) for k, v in timing.items() if k != "total"]
        print(table([*rows, *stages, ("wall seconds", timing["total"])]))
    return 0


def fresh(args, path, param: str = "out") -> Path:
    return fresh_output(path, args.force, param)


def _fresh_folder(args, folder, marker: str, param: str) -> Path:
    return fresh_folder(folder, marker, args.force, param)


def _trainable(name: str):
    system = get_system(name)
    if system.env_id is None:
        raise UsageError(f"cannot train on {name!r}; trainable systems: {', '.join(trainable())}")
    return system


def _register_system(args) -> None:  # --system module:Class: so files made for the user's system load
    if getattr(args, "system", None):
        system_class(args.system)


def cmd_solve(args) -> int:
    system = get_system(args.system)
    grid = Grid.for_system(system, parse_grid(args.grid))
    settings = SolverSettings(**field_values(args, SolverSettings))
    out = fresh(args, args.out or default_solution_path(system.name, settings.gamma, grid.shape,
                                                        horizon=settings.horizon))
    progress = SolveProgress(settings)
    try:
        with args.stages("solve"):
            sol = solve(system, grid, settings, progress=progress if progress.bar.show else None)
    finally:
        progress.close()
    with args.stages("save"):
        save_solution(sol, out)
    return emit(args, {**sol.summary(), "output": str(out)}, [*sol.rows(), ("output", str(out))])


def cmd_plot(args) -> int:
    _register_system(args)
    with args.stages("load"):
        sols = [load_solution(p) for p in args.solutions]
    out = _fresh_folder(args, args.out or default_plot_dir(sols[0].system.name), "*.png", "out")
    with args.stages("plot"):
        paths = plot_solutions(sols, out)
    return emit(args, {"figures": [str(p) for p in paths]}, [("figure", str(p)) for p in paths])


def cmd_train(args) -> int:
    system = _trainable(args.system)  # the arguments first: a usage error answers before torch is imported
    cfg = TrainConfig(**{**RECIPES[args.recipe], **field_values(args, TrainConfig)})
    label = args.recipe if cfg.filter == "lrsf" or cfg.safety_penalty else cfg.filter  # sac: "none"
    out = fresh(args, args.out or default_checkpoint_path(system.name, label, cfg.seed))
    log_path = fresh(args, out.with_suffix(".jsonl"))
    with args.stages("import torch"):
        import torch

        from ..agent.checkpoint import save_checkpoint
        from ..learning.threshold import training_certificates
        from ..learning.train import train
    torch.set_num_threads(cfg.torch_threads)
    lines = CertifyLines()  # the held-out certificates can take minutes on a fresh machine: say how far they are
    try:
        with args.stages("held-out certificates"):
            certs = training_certificates(system, cfg, DiskCache(on_compute=announce_compute,
                                                                 certify_progress=lines if enabled() else None))
    finally:
        lines.close()
    with Bar("train", total=cfg.episodes, unit="episode") as bar:
        failures = [0]

        def progress(rec):
            if rec.get("start", "reset") != "reset":
                return  # an exploring episode: the bar counts training episodes (from reset)
            failures[0] += bool(rec["failed"])
            bar.set(rec["episode"] + 1, **{"return": f"{rec['return']:.0f}", "failures": failures[0],
                                           "shield": f"{rec['shield_rate']:.2f}"})

        res = train(system, cfg, progress=progress if bar.show else None, stages=args.stages, certificates=certs)
    summary = res.summary()
    with args.stages("save"):
        save_checkpoint(res.agent, system, cfg, out, threshold_choice=res.threshold_choice,
                        extra={"recipe": args.recipe,
                               "training_summary": {k: v for k, v in summary.items() if k != "returns"}})
        res.write_log(log_path)
    for w in res.warnings():
        print(f"hjverify train: WARNING: {w}", file=sys.stderr)
    files = {"checkpoint": str(out), "log": str(log_path)}
    emit(args, {**summary, **files}, [*res.rows(), *files.items()])
    if res.threshold_verified is False and not args.allow_unverified_threshold:
        print(f"hjverify train: error: the threshold's closed-loop check failed; {out} is written for inspection "
              "but not verified (--allow-unverified-threshold accepts it)", file=sys.stderr)
        return 1
    return 0


def cmd_export(args) -> int:
    _register_system(args)
    regular_file(args.model, "model file", "model", error=CriticError)  # before torch is imported
    out = fresh(args, args.onnx, param="onnx")
    from ..agent.export import export_onnx

    with args.stages("export"):
        out = export_onnx(args.model, out)
    return emit(args, {"onnx": str(out)}, [("wrote", str(out))])


def cmd_experiment(args) -> int:
    _trainable(args.system)
    settings = ExperimentSettings(**field_values(args, ExperimentSettings))
    out_dir = _fresh_folder(args, args.out or default_experiment_dir(args.system), "experiment.md", "out")
    check_output(out_dir / "experiment.md", param="out")
    from ..learning.experiment import (  # torch: after the checks
        analyse,
        run_experiment,
        summary,
        write_report,
    )

    runs = len(settings.configs) * settings.resolved()[0].seeds
    with Bar("experiment", total=runs, unit="run") as bar, args.stages(f"experiment ({runs} runs)"):
        # each finished run is kept in <out>/runs: the same command again continues an interrupted experiment
        exp = run_experiment(args.system, settings, progress=(lambda d, t: bar.set(d, total=t)) if bar.show else None,
                             runs_dir=out_dir / "runs")
    with args.stages("analysis and report"):
        analysis = analyse(exp)
        paths = write_report(analysis, out_dir, args.command_line)
    result, rows = summary(analysis, paths)
    result["reused_runs"] = exp["reused_runs"]
    return emit(args, result, [("runs reused from " + str(out_dir / "runs"), str(exp["reused_runs"])), *rows])


def cmd_audit(args) -> int:
    _register_system(args)  # --system module:Class: a checkpoint of the user's system names it
    settings = AuditSettings(**field_values(args, AuditSettings))
    regular_file(args.model, "model file", "model", error=CriticError)  # a usage error answers before torch
    import torch

    torch.set_num_threads(1)  # small networks: one thread is much faster
    with args.stages("load the critic"):
        critic = load_critic(args.model, args.system, args.gamma, trust_model=args.trust_model,
                             params=args.system_params)
    if args.threshold is not None:
        critic.threshold = float(args.threshold)
    report_dir = _fresh_folder(args, args.report or default_report_dir(critic.system.name), "report.md", "report")
    check_report_folder(report_dir)  # before the work, not after it
    grid = None if args.solution else Grid.for_system(critic.system, parse_grid(args.grid))
    lines = CertifyLines()
    try:
        rep = run_audit(critic, settings, grid=grid, discounted_path=args.solution,
                        undiscounted_path=args.solution_inf, stages=args.stages,
                        cache=DiskCache(on_compute=announce_compute, certify_progress=lines if enabled() else None))
    finally:
        lines.close()
    with args.stages("report and figures"):
        report = write_audit_report(rep, report_dir, args.command_line)
    return emit(args, {**rep.to_json(), "report": str(report)}, [*rep.rows(), ("report", str(report))])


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
    out = fresh(args, args.out or default_certificate_path(system.name, hz.resolve(horizon, system), label))
    cache = DiskCache(on_compute=announce_compute)  # the set-up (kernels, heuristic) may take minutes: say so
    with Bar("certify", total=len(states), unit="state") as bar, args.stages(f"certify ({len(states)} states)"):
        def progress(stage, n_open):
            bar.set(len(states) - n_open, stage=stage, undecided=n_open)

        if args.cluster:
            with connect(args.cluster) as client:
                cert = certify_in_chunks(system, states, horizon, settings, resources=cache, chunk=args.chunk,
                                         client=client, progress=(lambda d, t: bar.set(d)) if bar.show else None)
        else:
            cert = certify_states(system, states, horizon, settings, resources=cache,
                                  progress=progress if bar.show else None)
    with args.stages("save"):
        save_certificate(cert, out)
    return emit(args, {**cert.summary(), "output": str(out)}, [*cert.rows(), ("output", str(out))])


def cmd_validate(args) -> int:
    _register_system(args)
    with args.stages("load"):
        sol = load_solution(args.solution)
    cert = None
    if args.certificate:
        with args.stages("check the certificate"):
            cert = load_certificate(args.certificate, DiskCache(), recheck=args.recheck)
    with args.stages("validate"):
        res = validate(sol, args.samples, hz.parse(args.horizon), args.seed, certificate=cert, resources=DiskCache())
    return emit(args, res, validation_rows(res, args.solution))


def cmd_bench(args) -> int:
    settings = bench.BenchSettings(**field_values(args, bench.BenchSettings))
    show = enabled()  # a line per grid unless progress is off

    def progress(row):
        if show:
            print(f"hjverify: bench {row['system']} {row['grid']}: {row['speedup']:.2f}x", file=sys.stderr)

    res = bench.run(args.systems, settings, progress)
    timing = args.stages.timing()
    print(dumps({**res, "timing": timing}) if args.format == "json"
          else f"{bench.format_result(res)}\nwall seconds  {timing['total']:.6g}")
    return 0


__all__ = ["cmd_audit", "cmd_bench", "cmd_certify", "cmd_experiment", "cmd_export", "cmd_plot", "cmd_solve",
           "cmd_train", "cmd_validate", "emit", "fresh"]
