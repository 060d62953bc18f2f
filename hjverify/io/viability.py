"""Viability-kernel files: format ``hjverify.viability-kernel`` version 1 (reads the earlier ``hjverify.cells``).

Arrays ``inner_level`` (int32: the cell is safe for this many steps; ``INVARIANT`` for ever), ``inner_action``
(int16) and ``outer_removed`` (int32: every state of the cell fails within this many steps; −1 never), and the
metadata: system with parameters, cells, horizon, iterations and convergence of both kernels, the rounding rule,
library versions and the content hash.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..certify.intervals import TRANSCENDENTAL_RELATIVE
from ..certify.viability import Cells, ViabilityKernel
from ..errors import ArtifactError
from ..horizon import from_json, to_json
from .artifact import check_hash, library_versions, read_artifact, write_artifact
from .solution import load_system

FORMAT, VERSION = "hjverify.viability-kernel", 1
_FORMATS = {FORMAT: (VERSION,), "hjverify.cells": (1,)}  #: what is read
ROUNDING = {"transcendental_relative": TRANSCENDENTAL_RELATIVE, "arithmetic": "one ulp outward (np.nextafter); "
            "a sum's bound kept where TwoSum shows it exact or erring outward"}


def save_viability_kernel(kernel: ViabilityKernel, path: str | os.PathLike) -> Path:
    """Write the inner levels and actions and the outer removal steps of ``kernel``."""
    meta = {
        "format": FORMAT, "format_version": VERSION, "system": kernel.system.describe(),
        "cells": kernel.cells.describe(), "horizon": to_json(kernel.horizon), "summary": kernel.summary(),
        "inner_iterations": kernel.inner_iterations, "outer_iterations": kernel.outer_iterations,
        "inner_converged": kernel.inner_converged, "outer_converged": kernel.outer_converged,
        "seconds": kernel.seconds, "rounding": ROUNDING, "libraries": library_versions(),
    }
    arrays = {"inner_level": kernel.inner_level, "inner_action": kernel.inner_action,
              "outer_removed": kernel.outer_removed}
    path, digest = write_artifact(path, meta, arrays)
    kernel.info.update(source=str(path), sha256=digest)
    return path


def load_viability_kernel(path: str | os.PathLike) -> ViabilityKernel:
    """Read a file of :func:`save_viability_kernel`, checking its hash and the arrays' shapes."""
    meta, arrays = _read(path)
    check_hash(path, meta, arrays, param="kernel")
    try:
        c = meta["cells"]
        cells = Cells(tuple(c["low"]), tuple(c["high"]), tuple(c["shape"]), tuple(c.get("periodic", ())))
        kernel = ViabilityKernel(
            load_system(meta["system"]), cells, from_json(meta["horizon"]), arrays["inner_level"],
            arrays["inner_action"], arrays["outer_removed"], int(meta["inner_iterations"]),
            int(meta["outer_iterations"]), bool(meta["inner_converged"]), bool(meta["outer_converged"]),
            float(meta["seconds"]), info={"source": str(path), "sha256": meta["sha256"]},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{path}: viability kernel metadata is missing or invalid ({exc})",
                            param="kernel") from None
    for name in ("inner_level", "inner_action", "outer_removed"):
        if getattr(kernel, name).shape != cells.shape:
            raise ArtifactError(f"{path}: {name} has shape {getattr(kernel, name).shape}, cells {cells.shape}",
                                param="kernel")
    return kernel


def _read(path):
    last = None
    for fmt, versions in _FORMATS.items():
        try:
            return read_artifact(path, fmt, versions, "viability kernel", param="kernel")
        except ArtifactError as exc:
            if "format is" not in str(exc):
                raise
            last = exc
    raise last


__all__ = ["FORMAT", "VERSION", "load_viability_kernel", "save_viability_kernel"]
