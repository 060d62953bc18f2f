"""Caching: when to reuse a file and when to compute, and where every output goes by default.

:class:`DiskCache` keeps results as files under a folder (``$HJVERIFY_GRIDS``, else ``./grids``): grid solutions,
viability kernels, invariant-set proofs and the audit's certified samples. It implements the three methods of
:class:`hjverify.certify.resources.Resources`, so a certification strategy given a ``DiskCache`` reuses what an
earlier process computed. A cached file is used only if it loads (format, version and hash checked) and is the
same problem (system and parameters, grid, settings); anything else is recomputed and rewritten. An unwritable
folder is not an error: the result is returned unsaved.

The default paths of every command's outputs are here too, so the command line holds no policy of its own:
cached results under :func:`grids_folder`, everything else a command writes under :func:`runs_folder`
(``$HJVERIFY_RUNS``, else ``./runs``; git-ignored, so a user's runs never replace the reference results the
documentation cites under ``reports/``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import horizon as hz
from .certify import Certificate, certify_states
from .certify.resources import key as resource_key
from .certify.viability import Cells, ViabilityKernel, viability_kernel
from .errors import ArtifactError, InputError
from .horizon import EPISODE
from .io.certificate import load_certificate, save_certificate
from .io.invariant import load_proof, save_proof
from .io.solution import load_solution, save_solution
from .io.viability import load_viability_kernel, save_viability_kernel
from .solving import Solution, SolverSettings, solve
from .solving.grid import Grid


def grids_folder() -> Path:
    """Where cached results live: ``$HJVERIFY_GRIDS``, or ``./grids``."""
    return Path(os.environ.get("HJVERIFY_GRIDS", "grids"))


def runs_folder() -> Path:
    """Where commands write by default: ``$HJVERIFY_RUNS``, or ``./runs``."""
    return Path(os.environ.get("HJVERIFY_RUNS", "runs"))


MAX_NAME = 120  #: longest generated file name: longer ones keep a readable prefix and a hash of the whole


def bounded_name(name: str, suffix: str = ".npz") -> str:
    """``name + suffix``, or, past :data:`MAX_NAME` characters, its first characters, ``_`` and a 16-digit hash
    of the whole name (distinct names stay distinct)."""
    if len(name) + len(suffix) <= MAX_NAME:
        return name + suffix
    digest = hashlib.sha256(name.encode()).hexdigest()[:16]
    return f"{name[: MAX_NAME - len(suffix) - 17]}_{digest}{suffix}"


def number_tag(x: float) -> str:
    """A float's exact shortest form, positional where that is short (0.9999999 is not 1), else scientific."""
    pos = np.format_float_positional(float(x), trim="-")
    return pos if len(pos) <= 16 else np.format_float_scientific(float(x), trim="-")


def default_solution_path(system_name: str, gamma: float, shape, root: str | os.PathLike | None = None,
                          horizon: int | None = None) -> Path:
    """``grids/<system>_gamma<γ>[_h<H>]_<n0>x<n1>….npz`` under ``root`` (default: :func:`grids_folder`)."""
    root = Path(root) if root is not None else grids_folder()
    h = f"_h{int(horizon)}" if horizon else ""
    return root / bounded_name(f"{system_name}_gamma{number_tag(gamma)}{h}_{'x'.join(str(n) for n in shape)}")


def default_certificate_path(system_name: str, horizon, label: str) -> Path:
    """``runs/certificates/<system>_h<H|inf>_<label>.npz``: where ``hjverify certify`` writes by default."""
    return runs_folder() / "certificates" / bounded_name(f"{system_name}_h{hz.short(horizon)}_{label}")


def default_plot_dir(system_name: str) -> Path:
    """``runs/<system>/``: ``hjverify plot``'s figures."""
    return runs_folder() / system_name


def default_checkpoint_path(system_name: str, label: str, seed: int) -> Path:
    """``runs/train/<system>_<label>_seed<S>.safetensors``: ``hjverify train``'s checkpoint."""
    return runs_folder() / "train" / bounded_name(f"{system_name}_{label}_seed{seed}", ".safetensors")


def default_report_dir(system_name: str) -> Path:
    """``runs/audit_<system>/``: ``hjverify audit``'s report."""
    return runs_folder() / f"audit_{system_name}"


def default_experiment_dir(system_name: str) -> Path:
    """``runs/experiment_<system>/``: ``hjverify experiment``'s report."""
    return runs_folder() / f"experiment_{system_name}"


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


def _same_solution(sol: Solution, system, grid: Grid, settings: SolverSettings) -> bool:
    s = sol.settings
    return (sol.success and sol.system.describe() == system.describe() and sol.grid == grid
            and s.gamma == settings.gamma and s.horizon == settings.horizon and s.dtype == settings.dtype
            and s.tol <= settings.tol)


def audit_states(system, n: int, seed: int = 0) -> np.ndarray:
    """``n`` states uniform in the system's sample box and inside the constraint set (``g ≥ 0``): the audit's
    certified sample and training's held-out samples."""
    rng = np.random.default_rng(seed)
    low, high = system.sample_box()
    out, have = [], 0
    for _ in range(1000):
        cand = rng.uniform(low, high, size=(max(2 * n, 256), system.state_dim))
        keep = cand[np.asarray(system.margin(cand)) >= 0]
        out.append(keep)
        have += len(keep)
        if have >= n:
            break
    return np.concatenate(out)[:n]


class DiskCache:
    """Results as files under ``root`` (default: :func:`grids_folder`, read when used). Implements
    :class:`hjverify.certify.resources.Resources`. ``on_compute(path)`` is called before anything is computed
    (the command line uses it to say so)."""

    def __init__(self, root: str | os.PathLike | None = None, on_compute: Callable[[Path], None] | None = None,
                 certify_progress: Callable[[int, int, str], None] | None = None):
        self._root = None if root is None else Path(root)
        self.on_compute = on_compute
        self.certify_progress = certify_progress  #: ``(done, total, stage)`` while a certificate is computed

    def _certify(self, system, states, h) -> Certificate:
        report = self.certify_progress
        progress = None if report is None else (lambda stage, n_open: report(len(states) - n_open, len(states), stage))
        return certify_states(system, states, h, resources=self, progress=progress)

    @property
    def root(self) -> Path:
        return self._root if self._root is not None else grids_folder()

    def solution(self, system, grid: Grid, settings: SolverSettings) -> Solution:
        """The solution of (system, grid, settings): a cached one if it is successful, for the same system,
        parameters, grid, γ, horizon and dtype, and at least as tight a tolerance; else solved and cached."""
        path = default_solution_path(system.name, settings.gamma, grid.shape, self.root, settings.horizon)
        return load_or_compute(path, load_solution, lambda sol: _same_solution(sol, system, grid, settings),
                               lambda: solve(system, grid, settings), save_solution, self.on_compute)

    def viability_kernel(self, system, cells: Cells) -> ViabilityKernel:
        """The viability kernels of ``system`` on ``cells`` to their fixed points."""
        path = self.root / bounded_name(f"{system.name}_cells_{'x'.join(map(str, cells.shape))}")

        def accept(k):
            return k.system.describe() == system.describe() and k.cells == cells and k.horizon is hz.FOREVER

        return load_or_compute(path, load_viability_kernel, accept, lambda: viability_kernel(system, cells),
                               save_viability_kernel, self.on_compute)

    def invariant_proof(self, system, name: str, params: dict, prove: Callable[[], dict]) -> dict:
        """The statistics of the proof of the invariant set ``name`` with ``params``, from a cached record of the
        same proof (hash-checked) or proved now and recorded."""
        proof_key = {"set": name, "system": system.describe(), "params": params}
        digest = hashlib.sha256(resource_key(proof_key).encode()).hexdigest()[:16]
        path = self.root / bounded_name(f"{system.name}_{name}_proof_{digest}")
        if path.exists():
            with contextlib.suppress(ArtifactError):
                return load_proof(path, proof_key)
        if self.on_compute is not None:
            self.on_compute(path)
        stats = prove()
        with contextlib.suppress(OSError, InputError):
            path, sha = save_proof(proof_key, stats, path)
            return {**stats, "path": str(path), "sha256": sha}
        return stats

    def certificate_of(self, system, states, horizon, label: str) -> Certificate:
        """The certificate of ``states`` for ``horizon`` (e.g. the audit's picture slice), cached under ``label``
        and a hash of the states; certified with this cache's resources."""
        h = hz.resolve(horizon, system)
        states = np.ascontiguousarray(states, np.float64)
        digest = hashlib.sha256(states.tobytes()).hexdigest()[:16]
        path = self.root / bounded_name(f"{system.name}_{label}_h{hz.short(h)}_{digest}")

        def accept(cert):
            return (cert.system.describe() == system.describe() and cert.horizon == h
                    and np.array_equal(cert.states, states))

        return load_or_compute(path, lambda p: load_certificate(p, self), accept,
                               lambda: self._certify(system, states, h), save_certificate, self.on_compute)

    def certified_sample(self, system, n: int, seed: int = 0, horizon=EPISODE, recheck: bool = False) -> Certificate:
        """The certificate of :func:`audit_states` (``n`` states, ``seed``), cached; certified with this cache's
        resources (``certify_progress`` hears how far it is). A cached file's witnesses are replayed when it is
        read, and with ``recheck`` its "unsafe" verdicts re-proven (``Certificate.checked`` says which)."""
        h = hz.resolve(horizon, system)
        states = audit_states(system, n, seed)
        path = self.root / bounded_name(f"{system.name}_audit_h{hz.short(h)}_n{n}_seed{seed}")

        def accept(cert):
            return cert.system.describe() == system.describe() and cert.horizon == h and np.array_equal(cert.states,
                                                                                                       states)

        return load_or_compute(path, lambda p: load_certificate(p, self, recheck=recheck), accept,
                               lambda: self._certify(system, states, h), save_certificate, self.on_compute)


__all__ = ["DiskCache", "audit_states", "default_certificate_path", "default_checkpoint_path",
           "default_experiment_dir", "default_plot_dir", "default_report_dir", "default_solution_path",
           "grids_folder", "load_or_compute", "runs_folder"]
