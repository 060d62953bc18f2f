"""Self-describing solution files: ``.npz`` with plain arrays and a JSON ``metadata`` string (no pickle).

Layout of format ``hjverify.solution`` version 2 (one list, :data:`PERSISTED`, drives both writing and reading):

| key        | content                                                                              |
|------------|--------------------------------------------------------------------------------------|
| values     | grid-shaped values (float32 or float64)                                              |
| residuals  | sup-norm change of each sweep, float64                                               |
| axis_k     | node coordinates of axis k, float64 (for readers; checked against the grid on load)  |
| metadata   | JSON: format, format_version, the persisted fields of the :class:`Solution` (system with |
|            | its parameters, grid, γ, settings, kernel that ran, iterations, success, status,      |
|            | message, seconds, box diagnostics), Bellman form, successor rule, library versions,   |
|            | and ``sha256``                                                                       |

``sha256`` covers the metadata (canonical JSON, without the hash itself) and the bytes of ``values`` and
``residuals``: editing either is detected on load. Version 1 files (whose hash covered the values only) are
still read.

Writes are atomic (:func:`hjverify.safeio.atomic_path`): the file is written under a temporary name in the target
folder, flushed to disk and renamed, so an interrupted write never leaves a partial file under the final name.
Reads check the file (a regular file of bounded size, an archive that does not expand beyond its limits) before
anything in it is parsed, and nothing is unpickled.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._json import clean, dumps, loads_untrusted
from .errors import ArtifactError, InputError
from .safeio import atomic_path, check_npy_header, check_npz, check_output, regular_file

FORMAT = "hjverify.solution"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


def library_versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("hjverify", "numpy", "jax", "jaxlib", "scipy", "torch", "gymnasium"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def array_hash(a: np.ndarray) -> str:
    """sha256 over dtype, shape and the C-order bytes of ``a``."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def file_hash(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def content_hash(metadata: dict, arrays: dict[str, np.ndarray]) -> str:
    """sha256 of the canonical JSON of ``metadata`` (its own ``sha256`` key left out) and of ``arrays``."""
    h = hashlib.sha256()
    meta = {k: v for k, v in metadata.items() if k != "sha256"}
    h.update(json.dumps(clean(meta), sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(array_hash(arrays[name]).encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------
# The persisted fields of a Solution


@dataclass(frozen=True)
class Persisted:
    """One field of :class:`~hjverify.solver.Solution` in the metadata: how it is written and read back."""

    key: str  #: metadata key, also the Solution field it fills
    dump: Callable[[Any], Any]  #: Solution -> JSON-ready value
    load: Callable[[Any], Any]  #: JSON value -> field value (raises ValueError / TypeError / KeyError if bad)
    optional: bool = False  #: a file without the key reads it as None (fields added within a format version)


def _load_system(d):
    from .systems import get_system

    return get_system(d["name"], d["params"])


def _load_grid(d):
    from .grid import Grid

    return Grid(tuple(d["low"]), tuple(d["high"]), tuple(d["shape"]))


def _load_settings(d):
    from .solver import SolverSettings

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
    Persisted("system", lambda s: s.system.describe(), _load_system),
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
ARRAYS = ("values", "residuals")


def solution_metadata(sol) -> dict:
    """The metadata written for ``sol`` (without its hash)."""
    from .bellman import BELLMAN_FORM
    from .solver import SUCCESSOR_RULE

    meta = {"format": FORMAT, "format_version": FORMAT_VERSION}
    meta.update({p.key: p.dump(sol) for p in PERSISTED})
    meta.update({"gamma": sol.gamma, "bellman_form": BELLMAN_FORM, "successor_rule": SUCCESSOR_RULE,
                 "libraries": library_versions()})
    return clean(meta)


def write_artifact(path: str | os.PathLike, metadata: dict, arrays: dict[str, np.ndarray],
                   derived: dict[str, np.ndarray] | None = None) -> tuple[Path, str]:
    """Write an ``.npz`` artifact atomically: ``arrays`` and ``derived`` arrays (for readers, not hashed) and a
    JSON ``metadata`` string whose ``sha256`` covers the metadata and ``arrays``. Returns ``(path, sha256)``."""
    path = check_output(path)
    meta = clean(metadata)
    meta["sha256"] = content_hash(meta, arrays)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, metadata=np.array(dumps(meta)), **arrays, **(derived or {}))
    return path, meta["sha256"]


def read_artifact(path: str | os.PathLike, fmt: str, versions, what: str, param: str | None = None,
                  members=None):
    """``(metadata, arrays)`` of an ``.npz`` artifact of format ``fmt`` in one of ``versions``. The file is checked
    first (a regular file, an archive within its size limits, only ``.npy`` members); nothing is unpickled. The
    content hash is checked by the caller (it depends on the version)."""
    path = regular_file(path, f"{what} file", param)
    names = check_npz(path, what, param)
    if "metadata.npy" not in names:
        raise ArtifactError(f"{path}: not an hjverify {what} file (its members are {names[:6]})", param=param)
    if members is not None:  # only the arrays this kind of file has (nothing else is read)
        extra = [n for n in names if n != "metadata.npy" and not members(n[: -len(".npy")])]
        if extra:
            raise ArtifactError(f"{path}: unexpected members {extra[:4]} in a {what} file", param=param)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = z["metadata"]
            if raw.dtype.kind not in "US" or raw.shape != ():
                raise ValueError(f"metadata is a {raw.dtype} array of shape {raw.shape}, not one string")
            meta = loads_untrusted(str(raw))
            arrays = {k: z[k] for k in z.files if k != "metadata"}
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, RuntimeError,
            NotImplementedError) as exc:
        raise ArtifactError(f"{path}: not a readable hjverify {what} file ({str(exc)[:160]})", param=param) from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"{path}: metadata is a JSON {type(meta).__name__}, not an object", param=param)
    if meta.get("format") != fmt:
        raise ArtifactError(f"{path}: format is {meta.get('format')!r}, expected {fmt!r}", param=param)
    if meta.get("format_version") not in versions:
        raise ArtifactError(f"{path}: format version {meta.get('format_version')!r} is not supported (this "
                            f"hjverify reads {', '.join(map(str, versions))})", param=param)
    for name, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ArtifactError(f"{path}: array {name!r} has dtype {a.dtype}, not a number type", param=param)
    return meta, arrays


def check_hash(path, meta: dict, arrays: dict[str, np.ndarray], param: str | None = None) -> str:
    """Verify the ``sha256`` written by :func:`write_artifact`; return it."""
    if content_hash(meta, arrays) != meta.get("sha256"):
        raise ArtifactError(f"{path}: content does not match its recorded sha256 (file corrupted or edited)",
                            param=param)
    return meta["sha256"]


def save_solution(sol, path: str | os.PathLike) -> Path:
    """Write ``sol`` to ``path`` atomically; record the path and the content hash on ``sol``; return the path."""
    arrays = {"values": np.asarray(sol.values), "residuals": np.asarray(sol.residuals, dtype=np.float64)}
    axes = {f"axis_{k}": ax for k, ax in enumerate(sol.grid.axes)}
    path, digest = write_artifact(path, solution_metadata(sol), arrays, axes)
    sol.source, sol.sha256 = str(path), digest
    return path


def load_solution(path: str | os.PathLike):
    """Read a solution written by :func:`save_solution` (format version 1 or 2), checking format, version, the
    content hash and the consistency of what the file claims."""
    from .solver import Solution

    meta, raw = read_artifact(path, FORMAT, READABLE_VERSIONS, "solution", param="solution",
                              members=lambda n: n in ("values", "residuals") or
                              (n.startswith("axis_") and n[5:].isdigit() and len(n) <= 8))
    path = Path(path)
    if not np.issubdtype(raw.get("values", np.zeros(0)).dtype, np.floating):
        raise ArtifactError(f"{path}: values are not floating point numbers", param="solution")
    if "values" not in raw:
        raise ArtifactError(f"{path}: no 'values' array", param="solution")
    arrays = {"values": raw["values"], "residuals": raw.get("residuals", np.zeros(0))}
    axes = [raw[f"axis_{k}"] for k in range(len(raw)) if f"axis_{k}" in raw]
    version = meta["format_version"]
    fields = _read_v1(path, meta, arrays) if version == 1 else _read_v2(path, meta, arrays)
    if fields["grid"].ndim != fields["system"].state_dim:
        raise ArtifactError(f"{path}: a {fields['grid'].ndim}-D grid for the {fields['system'].state_dim}-D system "
                            f"{fields['system'].name!r}", param="solution")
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
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, InputError) as exc:
            why = " ".join(str(exc).split())[:160]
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
            "system": _load_system(meta["system"]),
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
        why = " ".join(str(exc).split())[:160]
        raise ArtifactError(f"{path}: format-1 metadata is missing or invalid ({why})", param="solution") from None


# ---------------------------------------------------------------------------------------------------------
# Cached solutions


def grids_folder() -> Path:
    """Where cached solutions live: $HJVERIFY_GRIDS, or ./grids."""
    return Path(os.environ.get("HJVERIFY_GRIDS", "grids"))


def default_solution_path(system_name: str, gamma: float, shape, root: str | os.PathLike | None = None,
                          horizon: int | None = None) -> Path:
    """``grids/<system>_gamma<γ>[_h<H>]_<n0>x<n1>….npz`` under ``root`` (default: :func:`grids_folder`)."""
    root = Path(root) if root is not None else grids_folder()
    g = np.format_float_positional(float(gamma), trim="-")  # exact shortest repr: 0.9999999 is not 1
    h = f"_h{int(horizon)}" if horizon else ""
    return root / f"{system_name}_gamma{g}{h}_{'x'.join(str(n) for n in shape)}.npz"


def solve_cached(system, grid, settings, *, root: str | os.PathLike | None = None, on_solve=None):
    """The solution of (system, grid, settings) from the cache folder if a matching successful one is there,
    else a fresh solve, saved to the cache (when the folder is writable).

    A cached file is reused only if it is for the same system parameters, grid, γ, horizon and dtype, reports
    success, and its tolerance is at most the one asked for. ``on_solve(path)`` is called before solving.
    """
    from .solver import solve

    path = default_solution_path(system.name, settings.gamma, grid.shape, root, settings.horizon)
    return load_or_compute(path, load_solution, lambda sol: _matches(sol, system, grid, settings),
                           lambda: solve(system, grid, settings), save_solution, on_solve)


def load_or_compute(path: Path, load, accept, compute, save, on_compute=None):
    """The artifact at ``path`` if it loads and ``accept(artifact)``, else ``compute()``, saved to ``path`` when
    the folder is writable (``on_compute(path)`` is called first). A damaged cache file is recomputed."""
    if path.exists():
        with contextlib.suppress(ArtifactError):
            found = load(path)
            if accept(found):
                return found
    if on_compute is not None:
        on_compute(path)
    result = compute()
    with contextlib.suppress(OSError, InputError):
        save(result, path)
    return result


def _matches(sol, system, grid, settings) -> bool:
    s = sol.settings
    return (sol.success and sol.system.describe() == system.describe() and sol.grid == grid
            and s.gamma == settings.gamma and s.horizon == settings.horizon and s.dtype == settings.dtype
            and s.tol <= settings.tol)


# ---------------------------------------------------------------------------------------------------------
# Cell kernels and certificates

CELLS_FORMAT, CELLS_VERSION = "hjverify.cells", 1
CERT_FORMAT, CERT_VERSION = "hjverify.certificate", 1


def save_cell_kernel(kernel, path: str | os.PathLike) -> Path:
    """Write a :class:`~hjverify.viability.CellKernel` (inner levels and actions, outer removal steps)."""
    from .intervals import TRANSCENDENTAL_RELATIVE

    meta = {
        "format": CELLS_FORMAT, "format_version": CELLS_VERSION, "system": kernel.system.describe(),
        "cells": kernel.cells.describe(), "horizon": kernel.horizon, "summary": kernel.summary(),
        "inner_iterations": kernel.inner_iterations, "outer_iterations": kernel.outer_iterations,
        "inner_converged": kernel.inner_converged, "outer_converged": kernel.outer_converged,
        "seconds": kernel.seconds, "rounding": {"transcendental_relative": TRANSCENDENTAL_RELATIVE,
                                                "arithmetic": "one ulp outward (np.nextafter)"},
        "libraries": library_versions(),
    }
    arrays = {"inner_level": kernel.inner_level, "inner_action": kernel.inner_action,
              "outer_removed": kernel.outer_removed}
    path, _ = write_artifact(path, meta, arrays)
    return path


def load_cell_kernel(path: str | os.PathLike):
    from .viability import CellKernel, Cells

    meta, arrays = read_artifact(path, CELLS_FORMAT, (CELLS_VERSION,), "cell kernel", param="kernel")
    check_hash(path, meta, arrays, param="kernel")
    try:
        cells = Cells(tuple(meta["cells"]["low"]), tuple(meta["cells"]["high"]), tuple(meta["cells"]["shape"]))
        kernel = CellKernel(
            _load_system(meta["system"]), cells, meta["horizon"], arrays["inner_level"], arrays["inner_action"],
            arrays["outer_removed"], int(meta["inner_iterations"]), int(meta["outer_iterations"]),
            bool(meta["inner_converged"]), bool(meta["outer_converged"]), float(meta["seconds"]),
            info={"source": str(path), "sha256": meta["sha256"]},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{path}: cell kernel metadata is missing or invalid ({exc})", param="kernel") from None
    for name in ("inner_level", "inner_action", "outer_removed"):
        if getattr(kernel, name).shape != cells.shape:
            raise ArtifactError(f"{path}: {name} has shape {getattr(kernel, name).shape}, cells {cells.shape}",
                                param="kernel")
    return kernel


def kernel_cached(system, cells, *, root: str | os.PathLike | None = None):
    """The invariant cell kernel of ``system`` on ``cells`` (to its fixed point), from the cache folder or computed
    and cached."""
    from .viability import cell_kernel

    root = Path(root) if root is not None else grids_folder()
    path = root / f"{system.name}_cells_{'x'.join(map(str, cells.shape))}.npz"
    if path.exists():
        with contextlib.suppress(ArtifactError):
            k = load_cell_kernel(path)
            if k.system.describe() == system.describe() and k.cells == cells and k.horizon is None:
                return k
    k = cell_kernel(system, cells)
    with contextlib.suppress(OSError, InputError):
        save_cell_kernel(k, path)
    return k


def save_certificate(cert, path: str | os.PathLike) -> Path:
    """Write a :class:`~hjverify.certify.Certificate`: ``states``, ``verdict``, ``witness_actions`` (finite H),
    ``refuted_by``, ``method`` and the metadata (system, horizon, methods, settings, versions, hash)."""
    from .intervals import TRANSCENDENTAL_RELATIVE

    arrays = {"states": cert.states, "verdict": cert.verdict.astype(np.int8),
              "refuted_by": cert.refuted_by.astype(np.int32), "method": cert.method.astype(np.int8)}
    if cert.witness_actions is not None:
        arrays["witness_actions"] = cert.witness_actions.astype(np.int16)
    meta = {
        "format": CERT_FORMAT, "format_version": CERT_VERSION, "system": cert.system.describe(),
        "horizon": cert.horizon, "verdicts": {"1": "safe (witness)", "-1": "unsafe (every action sequence fails "
                                              "by refuted_by)", "0": "undecided"},
        "methods": list(cert.methods), "settings": cert.settings.describe(), "summary": cert.summary(),
        "info": cert.info, "rounding": {"transcendental_relative": TRANSCENDENTAL_RELATIVE,
                                        "arithmetic": "one ulp outward (np.nextafter)"},
        "libraries": library_versions(),
    }
    path, digest = write_artifact(path, meta, arrays)
    cert.source, cert.sha256 = str(path), digest
    return path


def load_certificate(path: str | os.PathLike):
    from .certify.core import Certificate, CertifySettings

    meta, arrays = read_artifact(path, CERT_FORMAT, (CERT_VERSION,), "certificate", param="certificate")
    check_hash(path, meta, arrays, param="certificate")
    try:
        s = dict(meta["settings"])
        settings = CertifySettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in s.items()})
        cert = Certificate(
            _load_system(meta["system"]), meta["horizon"], arrays["states"], arrays["verdict"],
            arrays.get("witness_actions"), arrays["refuted_by"], arrays["method"], tuple(meta["methods"]),
            settings, float(meta["summary"]["seconds"]), dict(meta["info"]), str(path), meta["sha256"],
        )
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as exc:
        why = " ".join(str(exc).split())[:160]
        raise ArtifactError(f"{path}: certificate metadata is missing or invalid ({why})",
                            param="certificate") from None
    _check_certificate(path, cert)
    return cert


def _check_certificate(path, cert) -> None:
    """The arrays agree with each other and with the system (the hash only says the file is as written)."""
    def bad(why):
        return ArtifactError(f"{path}: certificate {why}", param="certificate")

    n, d = len(cert.states), cert.system.state_dim
    h = cert.horizon
    if not (h is None or (isinstance(h, int) and not isinstance(h, bool) and h >= 1)):
        raise bad(f"horizon {h!r} is not a positive number of steps or null (forever)")
    if cert.states.ndim != 2 or cert.states.shape[1] != d or not np.all(np.isfinite(cert.states)):
        raise bad(f"states are not finite [N, {d}] for {cert.system.name}")
    for name in ("verdict", "refuted_by", "method"):
        a = getattr(cert, name)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise bad(f"{name} is not an integer array of length {n}")
    if not np.all(np.isin(cert.verdict, (-1, 0, 1))):
        raise bad("verdicts must be 1, -1 or 0")
    m = cert.method
    if np.any((m < -1) | (m >= len(cert.methods))) or np.any((m == -1) != (cert.verdict == 0)):
        raise bad("names a method it does not list (or a decided state without one)")
    ref = cert.refuted_by
    if np.any((cert.verdict == -1) & ((ref < 0) | (h is not None and ref > (h or 0)))) or np.any(
            (cert.verdict != -1) & (ref != -1)):
        raise bad("refuted_by disagrees with the verdicts and the horizon")
    w = cert.witness_actions
    if w is not None and (w.ndim != 2 or w.shape[0] != n or h is None or w.shape[1] != h):
        raise bad("witness_actions do not have shape [N, horizon]")


INVARIANT_FORMAT, INVARIANT_VERSION = "hjverify.invariant-proof", 1


def ellipsoid_proof_cached(system, params: dict, *, root: str | os.PathLike | None = None) -> dict:
    """The statistics of :func:`hjverify.certify.ellipsoid.prove` for ``system`` and the ellipsoid ``params``
    (``T``, ``c``, ``delta``), from the cache folder when a proof of the same system, set and proof version is
    there (hash-checked), else proved now and cached."""
    from .certify.ellipsoid import PROOF_VERSION, prove

    key = {"system": system.describe(), "ellipsoid": params, "proof_version": PROOF_VERSION}
    digest = hashlib.sha256(json.dumps(clean(key), sort_keys=True).encode()).hexdigest()[:16]
    root = Path(root) if root is not None else grids_folder()
    path = root / f"{system.name}_ellipsoid_proof_{digest}.npz"
    if path.exists():
        with contextlib.suppress(ArtifactError):
            meta, arrays = read_artifact(path, INVARIANT_FORMAT, (INVARIANT_VERSION,), "invariant proof")
            check_hash(path, meta, arrays)
            if meta.get("key") == clean(key):
                return {**meta["stats"], "path": str(path), "sha256": meta["sha256"]}
    stats = prove(system, params["T"], params["c"], params["delta"])
    meta = {"format": INVARIANT_FORMAT, "format_version": INVARIANT_VERSION, "key": key, "stats": stats,
            "libraries": library_versions()}
    with contextlib.suppress(OSError, InputError):
        path, sha = write_artifact(path, meta, {})
        return {**stats, "path": str(path), "sha256": sha}
    return stats


def load_states(path: str | os.PathLike) -> np.ndarray:
    """States from a ``.npy`` file (a plain numeric array; never unpickled)."""
    path = regular_file(path, "states file", "states", error=InputError)
    try:
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                raise InputError(f"{path}: not a .npy array; give an array of shape [N, d] saved with numpy.save",
                                 param="states")
            f.seek(0)
            check_npy_header(f, path.stat().st_size, str(path), "states", InputError)
    except OSError as exc:
        raise InputError(f"states file {str(path)!r} cannot be read ({exc.strerror})", param="states") from None
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy array of states ({str(exc)[:160]})", param="states") from None
    return arr
