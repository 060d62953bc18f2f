"""Command line: thin commands over library calls. Data on stdout, progress and errors on stderr.

Options come from the fields of the settings dataclasses (:func:`hjverify.options.add_field_options`), default
paths from :mod:`hjverify.cache`, and every result renders itself (``rows()``); the commands
(:mod:`.commands`) only translate. Library errors (:class:`~hjverify.errors.HjverifyError`) become one line on
stderr and exit status 2, in :func:`main`. The commands that need torch or JAX import their modules when they
run, so ``--help`` and a usage error answer at once. :func:`commands_block` renders README's Commands block from
this parser (a test compares them).
"""

from __future__ import annotations

import argparse
import shlex
import sys

from .. import __version__, bench
from ..agent.config import RECIPES, TrainConfig
from ..certify import CertifySettings
from ..certify.chunks import CHUNK
from ..cluster import address_option
from ..errors import HjverifyError
from ..evaluate.audit import AuditSettings
from ..learning.settings import ExperimentSettings
from ..options import Parser, add_field_options, finite_float, flag_for, json_object, seed_int, usage_block
from ..progress import MODES, Stages, set_mode
from ..safeio import Terminated, interrupts_at_safe_points
from ..solving import SolverSettings
from ..systems import available, trainable
from .commands import (
    cmd_audit,
    cmd_bench,
    cmd_certify,
    cmd_experiment,
    cmd_export,
    cmd_plot,
    cmd_solve,
    cmd_train,
    cmd_validate,
)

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
    add_field_options(s, TrainConfig, defaults=RECIPES["annealed"], defaults_from="of the annealed recipe")
    s.add_argument("--allow-unverified-threshold", action="store_true",
                   help="exit 0 even when the threshold's closed-loop check failed (the JSON says so either way)")
    s.add_argument("--out", help="checkpoint path (default runs/train/<system>_<recipe, or the filter if not "
                                 "lrsf>_seed<S>.safetensors; its log beside it, .jsonl)")
    s = command("export", cmd_export, "write a checkpoint's safety critic as ONNX ([N, d] float32 -> [N, A])")
    s.add_argument("model", help="hjverify checkpoint (.safetensors or .pt)")
    s.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
    _system_option(s)


def _add_certify(command) -> None:
    s = command("certify", cmd_certify, "proven per-state verdicts: safe (witness), unsafe (refutation), undecided")
    s.add_argument("system", help=_system_help())
    s.add_argument("--states", help="states to certify: a .npy file of shape [N, state_dim]")
    s.add_argument("--samples", type=int, help="or: N states uniform in the system's domain")
    s.add_argument("--seed", type=seed_int, default=0, help="seed of --samples (default: 0)")
    s.add_argument("--horizon", help="steps to stay safe, inf, or episode (default: the episode length)")
    add_field_options(s, CertifySettings)
    s.add_argument("--cluster", type=address_option, metavar="ADDRESS",
                   help="certify in chunks on a Dask cluster: local:N (N worker processes) or a scheduler address "
                   "(needs the distributed extra; the same certificate as one process)")
    s.add_argument("--chunk", type=int, default=CHUNK, help=f"states per chunk with --cluster (default: {CHUNK})")
    s.add_argument("--out", help="output .npz (default runs/certificates/<system>_h<H>_<states>.npz)")


def _add_audit(command) -> None:
    s = command("audit", cmd_audit, "measure a learned safety critic against certified truth and the grid values")
    s.add_argument("model", help="hjverify checkpoint (.safetensors, .pt), ONNX critic (.onnx) or grid solution "
                                 "(.npz: the grid's own Q_gamma); TorchScript and .pt2 only with --trust-model")
    s.add_argument("--system", help="system of a foreign critic (checkpoints know theirs)")
    s.add_argument("--gamma", type=finite_float, help="discount of a foreign critic")
    s.add_argument("--system-params", type=json_object, help="the system's parameters as JSON, when not its defaults")
    s.add_argument("--solution", help="V_gamma solution .npz (default: cached under $HJVERIFY_GRIDS, else ./grids, "
                                      "or solved)")
    s.add_argument("--solution-inf", "--solution-undiscounted", dest="solution_inf",
                   help="undiscounted (gamma = 1) solution .npz on the same grid")
    s.add_argument("--grid", help="grid for solutions computed on the fly: N, N1,N2,… or N1xN2x… (default: the "
                                  "system's)")
    s.add_argument("--threshold", type=finite_float,
                   help="the critic's safety threshold (default: the checkpoint's, 0 for a foreign critic)")
    add_field_options(s, AuditSettings)
    s.add_argument("--report", help="report folder (default runs/audit_<system>)")
    s.add_argument("--trust-model", action="store_true",
                   help="load TorchScript / torch.export critics, which run the code they carry (only for files "
                        "you trust; ONNX and hjverify checkpoints never need this)")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="hjverify", description="Hamilton-Jacobi reachability ground truth and verification of "
                                            "learned safety critics.")
    p.add_argument("--version", action="version", version=f"hjverify {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    def command(name, func, help, writes=True):
        s = sub.add_parser(name, help=help)  # a Parser too (argparse uses the parent's class)
        s.set_defaults(func=func, subparser=s, force=False)
        s.add_argument("--format", choices=("text", "json"), default="text", help="output format on stdout")
        s.add_argument("--progress", choices=MODES, default=None,
                       help="progress on stderr: a bar, plain lines (at most one per 10 s), or none (default: "
                            "$HJVERIFY_PROGRESS, else auto: a bar on a terminal, plain lines otherwise)")
        if writes:
            s.add_argument("--force", action="store_true", help="replace an existing output (default: refuse)")
        return s

    s = command("solve", cmd_solve, "grid value iteration for a system's safety value function")
    s.add_argument("system", help=_system_help())
    s.add_argument("--grid", help="nodes per axis: N, N1,N2,… or N1xN2x… (default: the system's)")
    add_field_options(s, SolverSettings)
    s.add_argument("--out", help="output .npz (default: the cache, $HJVERIFY_GRIDS or ./grids, "
                                 "<system>_gamma<γ>_<grid>.npz)")
    s = command("plot", cmd_plot, "PNG slices of the safe set of one or more solutions")
    s.add_argument("solutions", nargs="+", help="solution .npz files of one system and grid (e.g. γ=0.99 and γ=1)")
    s.add_argument("--out", help="output folder (default: runs/<system>)")
    _system_option(s)
    _add_model_commands(command)
    s = command("experiment", cmd_experiment, "SAC, the paper's filter, the annealed filter and the shield over "
                                              "seeds, with bootstrap intervals")
    s.add_argument("system", help=f"a system with an environment ({', '.join(trainable())})")
    add_field_options(s, ExperimentSettings)
    s.add_argument("--out", help="output folder (default runs/experiment_<system>)")
    _add_audit(command)
    _add_certify(command)
    s = command("validate", cmd_validate, "measure a value grid against certified verdicts", writes=False)
    s.add_argument("solution", help="solution .npz")
    s.add_argument("--samples", type=int, default=1000, help="uniform states to certify (default: 1000)")
    s.add_argument("--horizon", help="steps, inf, or episode (default: the solution's, else the episode's)")
    s.add_argument("--seed", type=seed_int, default=0, help="seed of the uniform states (default: 0)")
    s.add_argument("--certificate", help="use the states and verdicts of this certificate instead of certifying "
                   "new samples; before use its witnesses (H = inf: prefixes into the certified invariant set) are "
                   "replayed, and its 'unsafe' verdicts trusted unless --recheck")
    s.add_argument("--recheck", action="store_true", help="re-prove the certificate's 'unsafe' verdicts too")
    _system_option(s)
    s = command("bench", cmd_bench, "sweep speed of the fast kernels against the straightforward gather",
                writes=False)
    s.add_argument("systems", nargs="*", help="systems to benchmark (default: all)")
    add_field_options(s, bench.BenchSettings)
    return p


COMMON_OPTIONS = ("-h", "--format", "--progress", "--force")  #: every command's, said once in README's prose


def commands_block(width: int = 116) -> str:
    """README's Commands block: every command with all its options but the common ones, from this parser."""
    return usage_block(build_parser(), COMMON_OPTIONS, "hjverify ", width)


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
    set_mode(args.progress)
    args.stages = Stages()
    try:
        with interrupts_at_safe_points():
            return int(args.func(args) or 0)
    except HjverifyError as exc:
        flag = flag_for(args.subparser, exc.param)
        where = f" ({flag})" if flag and flag not in str(exc) else ""
        message = " ".join(str(exc).split())  # one line, whatever the message held
        print(f"hjverify {args.command}: error: {message}{where}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        word, rc = ("terminated", 143) if isinstance(exc, Terminated) else ("interrupted", 130)
        kept = ("no partial output was written" if args.command != "experiment" else
                "no report was written; the finished runs are kept in the output folder's runs/ and the same "
                "command continues from them")
        print(f"hjverify {args.command}: {word}; {kept}", file=sys.stderr)
        return rc


if __name__ == "__main__":
    sys.exit(main())
