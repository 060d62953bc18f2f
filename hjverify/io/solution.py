"""Solution files: format ``hjverify.solution`` version 2 (reads version 1).

| key        | content                                                                              |
|------------|--------------------------------------------------------------------------------------|
| values     | grid-shaped values (float32 or float64)                                              |
| residuals  | sup-norm change of each sweep, float64                                               |
| axis_k     | node coordinates of axis k, float64 (for readers; checked against the grid on load)  |
| metadata   | JSON: format, format_version, the persisted fields of the :class:`Solution` (system with |
|            | its parameters, grid, γ, settings, kernel that ran, iterations, success, status,      |
|            | message, seconds, box diagnostics), Bellman form, successor rule, library versions,   |
|            | and ``sha256``                                                                       |

One list, :data:`PERSISTED`, drives both writing and reading. ``sha256`` covers the metadata and the bytes of
``values`` and ``residuals``: editing either is detected on load. Version 1 files (whose hash covered the values
only) are still read.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._json import clean
from ..errors import ArtifactError, InputError
from ..solving import BELLMAN_FORM, SUCCESSOR_RULE, Solution, SolverSettings
from ..solving.grid import Grid
from ..systems import available, get_system
from .artifact import array_hash, check_hash, library_versions, read_artifact, write_artifact

FORMAT = "hjverify.solution"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


@dataclass(frozen=True)
class Persisted:
    """One field of :class:`~hjverify.solver.Solution` in the metadata: how it is written and read back."""

    key: str  #: metadata key, also the Solution field it fills
    dump: Callable[[Any], Any]  #: Solution -> JSON-ready value
    load: Callable[[Any], Any]  #: JSON value -> field value (raises ValueError / TypeError / KeyError if bad)
    optional: bool = False  #: a file without the key reads it as None (fields added within a format version)


def load_system(d):
    """The system a file's ``system`` block describes: the registered system of that name with the recorded
    parameters. The file's ``reference`` is never imported (a file does not choose what code runs): a system that
    is not registered here is an error that says how to register it; one whose code has changed since the file
    was written (another fingerprint) is refused as stale."""
    name, reference = d["name"], d.get("reference")
    if name not in available():
        how = f"pass --system {reference}, import its module, or install its entry point" if reference else (
            "register it first")
        raise InputError(f"the file is for system {name!r}, which is not registered in this process; {how}")
    system = get_system(name, d["params"])
    recorded, current = d.get("fingerprint"), system.fingerprint()
    if recorded is not None and current is not None and recorded != current:
        raise InputError(f"the file was made by other code of system {name!r} (fingerprint {recorded}, the code now "
                         f"gives {current}); compute it again with the current system")
    return system


def _load_grid(d):
    shape = tuple(d["shape"])
    if not all(isinstance(n, int) and not isinstance(n, bool) for n in shape):
        raise TypeError(f"grid shape {list(shape)} is not a list of integers")
    return Grid(tuple(d["low"]), tuple(d["high"]), shape, tuple(d.get("periodic", ())))


def _load_settings(d):
    return SolverSettings(**d)


def _number(x) -> float:
    return float("nan") if x is None else float(x)


def _typed(t):
    def load(x):
        if not isinstance(x, t) or isinstance(x, bool) and t is not bool:
            raise TypeError(f"expected {t.__name__}, got {type(x).__name__}")
        return x

    return load


#: Every persisted field, in file order. Arrays are listed in :data:`ARRAYS`.
PERSISTED: tuple[Persisted, ...] = (
    Persisted("system", lambda s: s.system.describe(), load_system),
    Persisted("grid", lambda s: s.grid.describe(), _load_grid),
    Persisted("settings", lambda s: s.settings.describe(), _load_settings),
    Persisted("kernel", lambda s: s.kernel, lambda x: x if x is None else _typed(str)(x)),
    Persisted("iterations", lambda s: s.iterations, _typed(int)),
    Persisted("success", lambda s: bool(s.success), _typed(bool)),
    Persisted("status", lambda s: s.status, _typed(str)),
    Persisted("message", lambda s: s.message, _typed(str)),
    Persisted("seconds", lambda s: s.seconds, _number),
    Persisted("verified_bound", lambda s: s.verified_bound, _number, optional=True),
    Persisted("box_exit_fraction", lambda s: s.box_exit_fraction, _number),
    Persisted("box_face_fraction", lambda s: s.box_face_fraction, _number),
)
#: The hashed arrays: name -> how it is taken from a Solution.
ARRAYS: dict[str, Callable[[Any], np.ndarray]] = {
    "values": lambda s: np.asarray(s.values),
    "residuals": lambda s: np.asarray(s.residuals, dtype=np.float64),
}


def solution_metadata(sol) -> dict:
    """The metadata written for ``sol`` (without its hash)."""
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION}
    meta.update({p.key: p.dump(sol) for p in PERSISTED})
    meta.update({"gamma": sol.gamma, "bellman_form": BELLMAN_FORM, "successor_rule": SUCCESSOR_RULE,
                 "libraries": library_versions()})
    return clean(meta)


def save_solution(sol, path: str | os.PathLike) -> Path:
    """Write ``sol`` to ``path`` atomically; record the path and the content hash on ``sol``; return the path."""
    arrays = {name: get(sol) for name, get in ARRAYS.items()}
    axes = {f"axis_{k}": ax for k, ax in enumerate(sol.grid.axes)}
    path, digest = write_artifact(path, solution_metadata(sol), arrays, axes)
    sol.source, sol.sha256 = str(path), digest
    return path


def load_solution(path: str | os.PathLike):
    """Read a solution written by :func:`save_solution` (format version 1 or 2), checking format, version, the
    content hash and the consistency of what the file claims."""
    meta, raw = read_artifact(path, FORMAT, READABLE_VERSIONS, "solution", param="solution",
                              members=lambda n: n in ARRAYS or
                              (n.startswith("axis_") and n[5:].isdigit() and len(n) <= 8))
    path = Path(path)
    if "values" not in raw:
        raise ArtifactError(f"{path}: no 'values' array", param="solution")
    if raw["values"].dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ArtifactError(f"{path}: values are {raw['values'].dtype.str}, not float32 or float64 in this machine's "
                            "byte order", param="solution")
    arrays = {"values": raw["values"], "residuals": raw.get("residuals", np.zeros(0))}
    axes = [raw[f"axis_{k}"] for k in range(len(raw)) if f"axis_{k}" in raw]
    version = meta["format_version"]
    fields = _read_v1(path, meta, arrays) if version == 1 else _read_v2(path, meta, arrays)
    extra = sorted(n for n in raw if n.startswith("axis_") and int(n[5:]) >= fields["grid"].ndim)
    if extra:
        raise ArtifactError(f"{path}: axis arrays {extra[:3]} beyond the grid's {fields['grid'].ndim} axes",
                            param="solution")
    if fields["grid"].ndim != fields["system"].state_dim:
        raise ArtifactError(f"{path}: a {fields['grid'].ndim}-D grid for the {fields['system'].state_dim}-D system "
                            f"{fields['system'].name!r}", param="solution")
    if fields["grid"].periodic != tuple(bool(p) for p in fields["system"].periodic):
        raise ArtifactError(f"{path}: the grid's periodic axes {list(fields['grid'].periodic)} are not the system's "
                            f"{[bool(p) for p in fields['system'].periodic]}", param="solution")
    if not np.all(np.isfinite(arrays["values"])):
        raise ArtifactError(f"{path}: values hold NaN or infinite numbers", param="solution")
    if arrays["residuals"].ndim != 1:
        raise ArtifactError(f"{path}: residuals are not a 1-D array", param="solution")
    sol = Solution(**fields, values=arrays["values"], residuals=arrays["residuals"], source=str(path),
                   sha256=meta["sha256"] if version == 2 else meta.get("values_sha256"))
    if tuple(sol.values.shape) != sol.grid.shape:
        raise ArtifactError(f"{path}: values shape {sol.values.shape} does not match grid {sol.grid.shape}")
    if len(axes) == sol.grid.ndim and not all(np.array_equal(a, b) for a, b in zip(axes, sol.grid.axes)):
        raise ArtifactError(f"{path}: axis arrays do not match the grid in the metadata")
    return sol


def _read_v2(path: Path, meta: dict, arrays: dict) -> dict:
    check_hash(path, meta, arrays, param="solution")
    out = {}
    for p in PERSISTED:
        try:
            out[p.key] = p.load(meta.get(p.key) if p.optional else meta[p.key])
        except InputError as exc:  # a readable field that names a problem (an unregistered system, other code)
            if p.key == "system":
                raise ArtifactError(f"{path}: {exc}", param="solution") from None
            why = " ".join(str(exc).split())[:320]
            raise ArtifactError(f"{path}: metadata field {p.key!r} is invalid ({why})", param="solution") from None
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            why = " ".join(str(exc).split())[:320]
            raise ArtifactError(f"{path}: metadata field {p.key!r} is missing or invalid ({why})",
                                param="solution") from None
    if meta.get("gamma") != out["settings"].gamma:
        raise ArtifactError(f"{path}: gamma {meta.get('gamma')!r} disagrees with the settings' "
                            f"{out['settings'].gamma!r}")
    return out


def _read_v1(path: Path, meta: dict, arrays: dict) -> dict:
    """Format 1: the hash covers the values only; convergence facts sit in a 'convergence' block."""
    if array_hash(arrays["values"]) != meta.get("values_sha256"):
        raise ArtifactError(f"{path}: values do not match their recorded hash (file corrupted or edited)")
    try:
        conv = meta["convergence"]
        return {
            "system": load_system(meta["system"]),
            "grid": _load_grid(meta["grid"]),
            "settings": _load_settings(meta["settings"]),
            "kernel": None,  # not recorded in format 1
            "iterations": int(conv["iterations"]),
            "success": bool(conv["converged"]),
            "status": str(conv["status"]),
            "message": str(conv["message"]),
            "seconds": _number(conv.get("seconds")),
            "verified_bound": float("nan"),  # not computed by format 1
            "box_exit_fraction": _number(conv.get("box_exit_fraction")),
            "box_face_fraction": _number(conv.get("box_face_fraction")),
        }
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, InputError) as exc:
        why = " ".join(str(exc).split())[:320]
        raise ArtifactError(f"{path}: format-1 metadata is missing or invalid ({why})", param="solution") from None


__all__ = ["FORMAT", "FORMAT_VERSION", "PERSISTED", "load_solution", "load_system", "save_solution",
           "solution_metadata"]
