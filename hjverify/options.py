"""Command-line options from dataclass fields: one place for defaults, help text and choices.

Every settings dataclass (``SolverSettings``, ``CertifySettings``, ``TrainConfig``, ``AuditSettings``,
``ExperimentSettings``, ``BenchSettings``) declares its fields with :func:`setting` (a default and a help line, and
optionally ``choices``); :func:`add_field_options` turns the named fields into ``--field-name`` options and
:func:`field_values` reads back those that were given. Validation stays in the dataclass. Also here: the parsers of
the value types options take and the :class:`Parser` that answers a usage error with one line.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import MISSING, field, fields

from .errors import HjverifyError

MAX_SEED = 2**32 - 1


class UsageError(HjverifyError):
    """Bad command-line input found by the command line itself."""


def setting(default, help: str, **meta):
    """A settings field whose default, help text and (optional) choices live in one place."""
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed in settings")
    return field(default=default, metadata={"help": help, **meta})


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2), like every other hjverify error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def finite_float(text: str) -> float:
    """A float option: a finite number (``nan`` and ``inf`` are refused where they enter)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def seed_int(text: str) -> int:
    """A seed option: an integer in [0, 2**32 - 1] (what numpy, torch and Gymnasium all accept)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{v} is outside [0, {MAX_SEED}]")
    return v


def int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None


def str_tuple(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def parse_grid(text: str | None):
    """``--grid``: one node count for every axis, or a count per axis separated by commas or ``x`` (``31,31,41,41``
    or ``31x31x41x41``, the form file names use)."""
    if text is None:
        return None
    try:
        sizes = [int(t) for t in text.lower().replace("x", ",").split(",")]
    except ValueError:
        raise UsageError(f"--grid {text!r} is not a node count or a list of counts such as 31,31,41,41 or "
                         "31x31x41x41") from None
    if any(n < 2 for n in sizes):
        raise UsageError(f"--grid {text!r}: every axis needs at least 2 nodes")
    return sizes[0] if len(sizes) == 1 else sizes


_PARSERS = {"float": finite_float, "int": int, "str": str, "int | None": int, "float | None": finite_float,
            "str | None": str, "tuple[int, ...]": int_tuple, "tuple[str, ...]": str_tuple}


def add_field_options(parser, cls, names=None, defaults=None, defaults_from: str = "") -> None:
    """Add ``--field-name`` options for the fields ``names`` (default: all) of dataclass ``cls``; unset options
    stay absent from the namespace, so the dataclass's own defaults apply. ``defaults`` (field -> value) are the
    defaults the command really uses (a recipe's), shown in the help as ``default (defaults_from): value``."""
    defaults = defaults or {}
    for f in fields(cls):
        if (names is not None and f.name not in names) or "help" not in f.metadata:
            continue
        flag = "--" + f.name.replace("_", "-")
        if str(f.type) == "bool":
            parser.add_argument(flag, dest=f.name, action="store_true", default=argparse.SUPPRESS,
                                help=f.metadata["help"])
            continue
        choices = f.metadata.get("choices")
        choices = choices() if callable(choices) else choices
        default = defaults.get(f.name, f.default if f.default is not MISSING else None)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        where = f" {defaults_from}" if f.name in defaults and defaults_from else ""
        kind = seed_int if f.name == "seed" else f.metadata.get("parse") or _PARSERS[str(f.type)]
        parser.add_argument(flag, dest=f.name, type=kind, choices=choices, default=argparse.SUPPRESS,
                            metavar=f.metadata.get("metavar"), help=f"{f.metadata['help']} (default{where}: {shown})")


def json_object(text: str) -> dict:
    """An argparse type: a JSON object (``'{"tau": 0.01}'``)."""
    import json

    try:
        value = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc.msg}): {text[:60]!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object such as '{{\"tau\": 0.01}}', got {text[:60]!r}")
    return value


def field_values(args, cls, **fixed) -> dict:
    """The options of :func:`add_field_options` that were given, as keyword arguments for ``cls``."""
    out = {f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)}
    return {**out, **fixed}


def flag_for(parser, param: str | None) -> str | None:
    """The option of ``parser`` that sets ``param`` (an API name), if it has one."""
    for action in getattr(parser, "_actions", []):
        if param and action.dest == param and action.option_strings:
            return action.option_strings[0]
    return None


def table(rows) -> str:
    """Labelled values, one per line, labels aligned (the text output of every command)."""
    rows = list(rows)
    if not rows:
        return ""
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {f'{v:.6g}' if isinstance(v, float) else v}" for k, v in rows)

def _usage_part(a) -> str:
    if not a.option_strings:
        name = a.metavar or a.dest.upper()
        return f"[{name} …]" if a.nargs == "*" else f"{name} [{name} …]" if a.nargs == "+" else name
    flag = a.option_strings[0]
    if a.nargs == 0:
        return f"[{flag}]"
    meta = a.metavar or ("{" + "|".join(map(str, a.choices)) + "}" if a.choices else a.dest.upper())
    return f"{flag} {meta}" if a.required else f"[{flag} {meta}]"


def usage_block(parser, skip=(), prefix: str = "", width: int = 116) -> str:
    """Every subcommand of ``parser`` with all its options but ``skip``, wrapped at ``width`` (an option and its
    value stay on one line): the form README's Commands block takes."""
    import textwrap

    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    lines = []
    for name, sp in sub.choices.items():
        parts = [f"{prefix}{name}"] + [_usage_part(a) for a in sp._actions
                                      if not (a.option_strings and a.option_strings[0] in skip)]
        glued = " ".join(p.replace(" ", "\0") for p in parts)
        lines += [w.replace("\0", " ") for w in textwrap.wrap(glued, width=width, subsequent_indent="    ",
                                                               break_on_hyphens=False, break_long_words=False)]
    return "\n".join(lines)


__all__ = ["usage_block", "MAX_SEED", "Parser", "UsageError", "add_field_options", "field_values", "finite_float", "flag_for",
           "json_object",
           "int_tuple", "parse_grid", "seed_int", "setting", "str_tuple", "table"]
