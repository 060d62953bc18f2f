"""Self-describing solution files: ``.npz`` with plain arrays and a JSON ``metadata`` string (no pickle).

Layout (format ``hjverify.solution`` version 1):

| key        | content                                                                   |
|------------|---------------------------------------------------------------------------|
| values     | grid-shaped values (float32 or float64)                                   |
| axis_k     | node coordinates of axis k, float64                                       |
| residuals  | sup-norm change of each sweep                                             |
| metadata   | JSON: format, version, system (name, params, states, actions), grid, γ,   |
|            | settings, Bellman form, successor rule, convergence, library versions,    |
|            | sha256 of ``values``                                                      |

Writes are atomic: the file is written under a temporary name in the target folder, flushed to disk and then
renamed, so an interrupted write never leaves a partial file under the final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import tempfile
from pathlib import Path

import numpy as np

from ._json import dumps

FORMAT = "hjverify.solution"
FORMAT_VERSION = 1


class ArtifactError(ValueError):
    """A file that is not a valid hjverify artifact (wrong format, version, or corrupted)."""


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


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; on success rename it to ``path``, on any error remove it."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_writable(path: str | os.PathLike) -> Path:
    """Create the parent folder if needed and check that ``path`` can be written; return it as a Path."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ValueError(f"output path {str(path)!r} is a directory; give a file name ending in .npz")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create output folder {str(folder)!r}: {exc.strerror}; choose another --out") from None
    try:  # the only reliable test (root ignores permission bits; some file systems refuse anyway)
        fd, probe = tempfile.mkstemp(prefix=".hjverify-probe.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"output folder {str(folder)!r} is not writable ({exc.strerror}); choose another --out") from None
    return path


def solution_metadata(sol) -> dict:
    from .bellman import BELLMAN_FORM
    from .solver import SUCCESSOR_RULE

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "system": sol.system.describe(),
        "grid": sol.grid.describe(),
        "gamma": sol.gamma,
        "settings": sol.settings.describe(),
        "bellman_form": BELLMAN_FORM,
        "successor_rule": SUCCESSOR_RULE,
        "convergence": {k: v for k, v in sol.summary().items() if k not in ("system", "gamma", "grid_shape")},
        "libraries": library_versions(),
        "values_sha256": array_hash(sol.values),
    }


def save_solution(sol, path: str | os.PathLike) -> Path:
    """Write ``sol`` to ``path`` atomically; return the path."""
    path = check_writable(path)
    meta = solution_metadata(sol)
    arrays = {"values": sol.values, "residuals": np.asarray(sol.residuals, dtype=np.float64)}
    for k, ax in enumerate(sol.grid.axes):
        arrays[f"axis_{k}"] = ax
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, metadata=np.array(dumps(meta)), **arrays)
    return path


def read_metadata(path: str | os.PathLike) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["metadata"]))
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{path}: not an hjverify solution file ({exc})") from None


def load_solution(path: str | os.PathLike):
    """Read a solution written by :func:`save_solution`, checking format, version and the values hash."""
    from .grid import Grid
    from .solver import Solution, SolverSettings
    from .systems import get_system

    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"solution file {str(path)!r} does not exist; run `hjverify solve` first")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["metadata"]))
            values = z["values"]
            residuals = z["residuals"] if "residuals" in z else np.zeros(0)
    except (OSError, ValueError, KeyError, json.JSONDecodeError, EOFError) as exc:
        raise ArtifactError(f"{path}: not a readable hjverify solution file ({exc})") from None
    if meta.get("format") != FORMAT:
        raise ArtifactError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: format version {meta.get('format_version')} is not supported (this hjverify reads "
            f"{FORMAT_VERSION}); re-run `hjverify solve`"
        )
    if array_hash(values) != meta.get("values_sha256"):
        raise ArtifactError(f"{path}: values do not match their recorded hash (file corrupted or edited)")
    sysd = meta["system"]
    system = get_system(sysd["name"], sysd["params"])
    grid = Grid(**{k: tuple(v) for k, v in meta["grid"].items()})
    if tuple(values.shape) != grid.shape:
        raise ArtifactError(f"{path}: values shape {values.shape} does not match grid {grid.shape}")
    conv = meta["convergence"]
    sol = Solution(
        system=system,
        grid=grid,
        settings=SolverSettings(**meta["settings"]),
        values=values,
        iterations=int(conv["iterations"]),
        residuals=residuals,
        seconds=float(conv["seconds"]),
        success=bool(conv["converged"]),
        status=conv["status"],
        message=conv["message"],
        box_exit_fraction=_num(conv.get("box_exit_fraction")),
        box_face_fraction=_num(conv.get("box_face_fraction")),
        extra={"metadata": meta, "path": str(path)},
    )
    return sol


def _num(x) -> float:
    return float("nan") if x is None else float(x)


def default_solution_path(
    system_name: str, gamma: float, shape, root: str | os.PathLike | None = None, horizon: int | None = None
) -> Path:
    """``grids/<system>_gamma<γ>[_h<H>]_<n0>x<n1>….npz`` under ``root`` (default: $HJVERIFY_GRIDS or ./grids)."""
    root = Path(root or os.environ.get("HJVERIFY_GRIDS", "grids"))
    g = f"{gamma:.6g}"
    h = f"_h{int(horizon)}" if horizon else ""
    return root / f"{system_name}_gamma{g}{h}_{'x'.join(str(n) for n in shape)}.npz"
