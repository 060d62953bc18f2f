"""Regular grids: per-axis bounds and node counts; nodes include both bounds, except on periodic axes.

Node ``i`` on axis ``k`` sits at ``low[k] + i·(high[k] − low[k])/(n[k] − 1)``. A periodic axis (an angle) is the
circle ``[low, high)``: its ``n`` nodes sit at ``low + i·(high − low)/n`` (``high`` is node 0 again), the last
cell joins node ``n − 1`` to node 0, and every point of the line lies on it after wrapping. Values on a grid are
arrays of shape ``grid.shape`` indexed ``[i_0, …, i_{d−1}]`` (``indexing="ij"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Grid:
    low: tuple[float, ...]  #: lower bound per axis (state units)
    high: tuple[float, ...]  #: upper bound per axis (periodic: low + the period)
    shape: tuple[int, ...]  #: node count per axis
    periodic: tuple[bool, ...] = ()  #: per axis: periodic (default: none)

    def __post_init__(self):
        low = tuple(float(v) for v in self.low)
        high = tuple(float(v) for v in self.high)
        shape = tuple(int(n) for n in self.shape)
        periodic = tuple(bool(p) for p in self.periodic) or (False,) * len(shape)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "periodic", periodic)
        if len(periodic) != len(shape):
            raise InputError(f"grid periodic flags {periodic} do not match its {len(shape)} axes", param="grid")
        if not (len(low) == len(high) == len(shape)) or not shape:
            raise InputError(f"grid bounds and shape disagree: low {low}, high {high}, shape {shape}", param="grid")
        for k, (lo, hi, n) in enumerate(zip(low, high, shape)):
            if n < 2:
                raise InputError(f"grid axis {k} has {n} nodes; every axis needs at least 2", param="nodes")
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise InputError(f"grid axis {k} has bounds [{lo}, {hi}]; need finite low < high", param="grid")

    @classmethod
    def for_system(cls, system, nodes: int | Sequence[int] | None = None) -> Grid:
        """The system's default domain with its default node counts, or ``nodes`` (one int, or one per axis)."""
        low, high, default = system.default_domain()
        if nodes is None:
            shape = default
        elif isinstance(nodes, (int, np.integer)):
            shape = (int(nodes),) * len(low)
        else:
            shape = tuple(int(n) for n in nodes)
            if len(shape) != len(low):
                raise InputError(
                    f"nodes has {len(shape)} sizes but {system.name} has {len(low)} state axes; "
                    f"give one size or {len(low)} sizes",
                    param="nodes",
                )
        return cls(low, high, shape, tuple(system.periodic))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacing(self) -> np.ndarray:
        cells = np.array(self.shape) - 1 + np.array(self.periodic, dtype=int)  # a periodic axis has n cells
        return (np.array(self.high) - np.array(self.low)) / cells

    @property
    def axes(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, n, endpoint=not p) for lo, hi, n, p in
                zip(self.low, self.high, self.shape, self.periodic)]

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    def states(self, dtype=np.float64) -> np.ndarray:
        """All nodes, shape ``[*shape, d]``."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack(mesh, axis=-1).astype(dtype, copy=False)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``[...]``: point lies in the closed box (any finite value along a periodic axis)."""
        p = np.asarray(points)
        per = np.array(self.periodic)
        ok = ((p >= np.array(self.low)) & (p <= np.array(self.high))) | (per & np.isfinite(p))
        return np.all(ok, axis=-1)

    def describe(self) -> dict:
        out = {"low": list(self.low), "high": list(self.high), "shape": list(self.shape)}
        if self.any_periodic:
            out["periodic"] = list(self.periodic)
        return out
