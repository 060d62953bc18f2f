"""Regular grids: per-axis bounds and node counts; nodes include both bounds.

Node ``i`` on axis ``k`` sits at ``low[k] + i·(high[k] − low[k])/(n[k] − 1)``. Values on a grid are arrays of
shape ``grid.shape`` indexed ``[i_0, …, i_{d−1}]`` (``indexing="ij"``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Grid:
    low: tuple[float, ...]  #: lower bound per axis (state units)
    high: tuple[float, ...]  #: upper bound per axis
    shape: tuple[int, ...]  #: node count per axis

    def __post_init__(self):
        low = tuple(float(v) for v in self.low)
        high = tuple(float(v) for v in self.high)
        shape = tuple(int(n) for n in self.shape)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "shape", shape)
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
        return cls(low, high, shape)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacing(self) -> np.ndarray:
        return (np.array(self.high) - np.array(self.low)) / (np.array(self.shape) - 1)

    @property
    def axes(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, n) for lo, hi, n in zip(self.low, self.high, self.shape)]

    def states(self, dtype=np.float64) -> np.ndarray:
        """All nodes, shape ``[*shape, d]``."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack(mesh, axis=-1).astype(dtype, copy=False)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``[...]``: point lies in the closed box."""
        p = np.asarray(points)
        return np.all((p >= np.array(self.low)) & (p <= np.array(self.high)), axis=-1)

    def describe(self) -> dict:
        return {"low": list(self.low), "high": list(self.high), "shape": list(self.shape)}
