"""What a certification strategy needs computed, and who computes it.

A strategy may need a grid value (its search heuristic), a viability kernel (its invariant set and an outer
refutation) or the proof of an invariant set. It asks a :class:`Resources` object, passed to its constructor, and
never imports a cache: :class:`MemoryResources` (the default) computes each once per process and keeps it in
memory; :class:`hjverify.cache.DiskCache` implements the same three methods over files under ``grids/`` (what the
command line, the audit and the shield use), so a second process reuses the first one's work.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from .._json import clean
from ..solving import Solution, SolverSettings, solve
from ..solving.grid import Grid
from .viability import Cells, ViabilityKernel, viability_kernel


@runtime_checkable
class Resources(Protocol):
    """The three things a strategy may ask for. Each must return exactly what the computation would."""

    def solution(self, system, grid: Grid, settings: SolverSettings) -> Solution:
        """The grid value of ``system`` on ``grid`` with ``settings`` (a successful solve)."""

    def viability_kernel(self, system, cells: Cells) -> ViabilityKernel:
        """The inner and outer viability kernels of ``system`` on ``cells``, to their fixed points."""

    def invariant_proof(self, system, name: str, params: dict, prove: Callable[[], dict]) -> dict:
        """The statistics ``prove()`` returns for the invariant set ``name`` with ``params`` of ``system``."""


def key(*parts) -> str:
    """A canonical string of JSON-able parts (system descriptions, grids, settings): the memory's key."""
    return json.dumps(clean(list(parts)), sort_keys=True)


class MemoryResources:
    """Computes what is asked once per process and keeps it (no file is read or written)."""

    def __init__(self):
        self._memo: dict[str, object] = {}

    def _get(self, k: str, compute):
        if k not in self._memo:
            self._memo[k] = compute()
        return self._memo[k]

    def solution(self, system, grid, settings):
        return self._get(key("solution", system.describe(), grid.describe(), settings.describe()),
                         lambda: solve(system, grid, settings))

    def viability_kernel(self, system, cells):
        return self._get(key("viability", system.describe(), cells.describe()),
                         lambda: viability_kernel(system, cells))

    def invariant_proof(self, system, name, params, prove):
        return self._get(key("invariant", name, system.describe(), params), prove)


#: the resources a strategy uses when it is given none
DEFAULT_RESOURCES = MemoryResources()

__all__ = ["DEFAULT_RESOURCES", "MemoryResources", "Resources", "key"]
