"""Sound viability kernels on cells: the set-valued counterpart of the value grid.

The grid box is cut into closed cells. For every cell ``C`` and action ``a``, :func:`hjverify.intervals.box_image`
gives a box ``F(C, a)`` that contains the environment's float successor of every state of ``C``; the cells that
cover it are found by exact comparison with the cells' float edges (a box that ends on a face needs only the cells
on its side: a face belongs to both closed cells), and along periodic axes with a margin of 1e-9 cells.

* **Inner kernel** (states proven safe). ``K_0`` = cells on which ``g ≥ 0`` everywhere; ``K_{j+1}`` = the cells of
  ``K_j`` with an action whose image lies inside the grid box and overlaps only cells of ``K_j``. A state in a
  cell of ``K_j`` stays safe for ``j`` steps (by induction: its successor under that action lies in a cell of
  ``K_{j−1}``). At a fixed point ``K_{j+1} = K_j`` every kept cell has an action that maps it into the kept
  set: the set is invariant, and its states are safe forever under the policy "take the recorded action of a
  kept cell that contains the state". Leaving the grid box counts as failure.
* **Outer kernel** (states proven unsafe). ``S_0`` = the cells not failed everywhere; ``S_{j+1}`` = the cells of
  ``S_j`` with an action whose image touches a cell of ``S_j`` or the part of the outside of the grid box that
  is not certainly failed (leaving the box counts as "possibly safe"). A state in a cell removed at iteration
  ``j`` fails within ``j`` steps under every action sequence (by induction: every successor lies in a removed
  cell or in the certainly failed outside).

**Periodic axes** (angles, ``StateVar(periodic=True)``) wrap: an image that runs past ``high`` continues at
``low``, nothing leaves the box along them, and a state is in the cell of its wrapped coordinate. The system's step
need not wrap, so the environment's angle may grow without bound; the float step at a large angle rounds at that
magnitude. Cells and images are therefore widened by :data:`PERIODIC_MARGIN` on periodic axes, which covers the
rounding of the wrap and of the step for every periodic coordinate within ``±``:data:`PERIODIC_RANGE` (2^24, more
than 10^8 steps of a heading that turns 0.1 rad per step): the kernels' claims hold while the environment's
periodic coordinates stay in that range.

``levels`` record, per cell, the last inner iteration it survived (:data:`INVARIANT` for the fixed point) and the
iteration at which the outer kernel removed it (:data:`NEVER` if it was not). ``horizon`` is the number of
iterations asked for (:data:`hjverify.horizon.FOREVER`: to the fixed points).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..cores import serial_below
from ..errors import InputError
from ..horizon import FOREVER
from ..safeio import check_interrupt
from .intervals import box_image, box_margin

INVARIANT = np.iinfo(np.int32).max  #: inner level of a cell in the invariant fixed point
NEVER = -1  #: outer removal step of a cell that was never removed
_EDGE_MARGIN = 1e-9  # cells: an image this close to a face also counts the cell beyond it
_CHUNK = 1 << 16  # cells per chunk when computing images
PERIODIC_RANGE = float(2**24)  #: the claims hold while every periodic coordinate stays within ±this
PERIODIC_MARGIN = 4 * PERIODIC_RANGE * 2.0**-52  #: widening of cells and images on periodic axes (1.5e-8)


@dataclass(frozen=True)
class Cells:
    """A box cut into ``shape`` closed cells per axis; cell edges are ``linspace(low, high, n + 1)``. On a
    ``periodic`` axis the last cell's upper edge is the first cell's lower edge."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "low", tuple(float(v) for v in self.low))
        object.__setattr__(self, "high", tuple(float(v) for v in self.high))
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "periodic", tuple(bool(p) for p in self.periodic) or (False,) * len(self.shape))
        if len(self.periodic) != len(self.shape):
            raise InputError(f"cells: periodic flags {self.periodic} do not match the shape {self.shape}",
                             param="cells")
        if not (len(self.low) == len(self.high) == len(self.shape)) or any(n < 1 for n in self.shape):
            raise InputError(f"cells: bounds and shape disagree or are empty: {self}", param="cells")
        if not all(np.isfinite(lo) and np.isfinite(hi) and lo < hi for lo, hi in zip(self.low, self.high)):
            raise InputError(f"cells: need finite low < high on every axis, got {self.low}, {self.high}",
                             param="cells")

    @classmethod
    def for_system(cls, system, shape) -> Cells:
        low, high, _ = system.default_domain()
        shape = (int(shape),) * len(low) if np.isscalar(shape) else tuple(shape)
        if len(shape) != len(low):
            raise InputError(f"cells has {len(shape)} sizes but {system.name} has {len(low)} state axes",
                             param="cells")
        return cls(low, high, shape, system.periodic)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def edges(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, n + 1) for lo, hi, n in zip(self.low, self.high, self.shape)]

    def boxes(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` of cells ``start..stop`` in flat (C) order, ``[M, d]``."""
        idx = np.unravel_index(np.arange(start, stop), self.shape)
        e = self.edges
        lo = np.stack([e[k][idx[k]] for k in range(self.ndim)], axis=-1)
        hi = np.stack([e[k][idx[k] + 1] for k in range(self.ndim)], axis=-1)
        return lo, hi

    def index_range(self, lo: np.ndarray, hi: np.ndarray):
        """The cells whose closed boxes cover boxes ``[lo, hi]`` (``[M, d]``): ``(first, last)`` index per axis,
        not clipped to the grid (below 0, or ``n`` and above: beyond it). Along an ordinary axis the bounds are
        compared with the cells' own float edges, exactly: a box that ends on a face needs no cell beyond it (the
        face belongs to both closed cells). Along a periodic axis (wrapped, rounded arithmetic) a box within 1e-9
        cells of a face also counts the cell beyond it."""
        low, n = np.asarray(self.low), np.asarray(self.shape)
        width = (np.asarray(self.high) - low) / n
        with np.errstate(invalid="ignore", over="ignore"):
            first = np.floor((lo - low) / width - _EDGE_MARGIN)
            last = np.floor((hi - low) / width + _EDGE_MARGIN)
        for k, e in enumerate(self.edges):
            if not self.periodic[k]:
                first[:, k] = np.where(lo[:, k] == e[-1], n[k] - 1, np.searchsorted(e, lo[:, k], "right") - 1)
                last[:, k] = np.where(hi[:, k] == e[0], 0, np.searchsorted(e, hi[:, k], "left") - 1)
                last[:, k] = np.maximum(last[:, k], first[:, k])  # a point on a face: the cell above it
                first[np.isnan(lo[:, k]), k], last[np.isnan(hi[:, k]), k] = -np.inf, np.inf
        big = 2 * int(n.max()) + 2  # anything beyond the grid, kept finite
        if any(self.periodic):  # wrap: first in [0, n), last − first < n (or every cell), in a doubled index space
            per = np.asarray(self.periodic)
            every = ~np.isfinite(first) | ~np.isfinite(last) | (last - first + 1 >= n)
            f0 = np.mod(np.nan_to_num(first), n)
            wf = np.where(every, 0, f0)
            wl = np.where(every, n - 1, f0 + np.nan_to_num(last - first))
            first, last = np.where(per, wf, first), np.where(per, wl, last)
        first = np.clip(np.nan_to_num(first, nan=-big, neginf=-big, posinf=big), -big, big).astype(np.int64)
        last = np.clip(np.nan_to_num(last, nan=big, neginf=-big, posinf=big), -big, big).astype(np.int64)
        return first, last

    def inside(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Boxes ``[lo, hi]`` that lie in the grid box (periodic axes: always)."""
        ok = (lo >= np.asarray(self.low)) & (hi <= np.asarray(self.high)) | np.asarray(self.periodic)
        return np.all(ok, axis=1)

    def widen_periodic(self, lo: np.ndarray, hi: np.ndarray):
        """Boxes widened by :data:`PERIODIC_MARGIN` along periodic axes (see the module docstring)."""
        if not any(self.periodic):
            return lo, hi
        m = np.where(np.asarray(self.periodic), PERIODIC_MARGIN, 0.0)
        return lo - m, hi + m

    def containing(self, states: np.ndarray) -> np.ndarray:
        """Flat indices of the cells whose closed box contains each state, ``[N, 2^d]`` (repeats where a state
        lies inside one cell; −1 where outside the box). A periodic coordinate is wrapped first."""
        s = np.array(states, dtype=np.float64).reshape(-1, self.ndim)
        e = self.edges
        cands = []
        for k in range(self.ndim):
            x, n = s[:, k], self.shape[k]
            if self.periodic[k]:
                period = self.high[k] - self.low[k]
                with np.errstate(invalid="ignore"):
                    x = self.low[k] + np.mod(x - self.low[k], period)
                x = np.where(x >= self.high[k], self.low[k], x)  # np.mod can round up to the period itself
            i = np.clip(np.searchsorted(e[k], x, side="right") - 1, 0, n - 1)
            on_face = x == e[k][i]
            if self.periodic[k]:  # on a face: the cell below too, across the seam at low
                below = np.where(on_face, (i - 1) % n, i)
                inside = np.isfinite(x)
            else:
                below = np.where((i > 0) & on_face, i - 1, i)
                inside = (x >= e[k][0]) & (x <= e[k][-1])
            cands.append((np.where(inside, i, -1), np.where(inside, below, -1)))
        out = []
        for choice in itertools.product((0, 1), repeat=self.ndim):
            idx = [cands[k][c] for k, c in enumerate(choice)]
            bad = np.any(np.stack(idx) < 0, axis=0)
            flat = np.ravel_multi_index([np.maximum(i, 0) for i in idx], self.shape)
            out.append(np.where(bad, -1, flat))
        return np.stack(out, axis=1)

    def describe(self) -> dict:
        out = {"low": list(self.low), "high": list(self.high), "shape": list(self.shape)}
        if any(self.periodic):
            out["periodic"] = list(self.periodic)
        return out


@dataclass
class CellImages:
    """Per action, the cells overlapped by every cell's image, and how the image meets the outside of the box."""

    first: np.ndarray  #: [A, M, d] int32, first overlapped cell index per axis (not clipped)
    last: np.ndarray  #: [A, M, d] int32
    inside: np.ndarray  #: [A, M] bool, the image lies in the grid box
    outside_may_survive: np.ndarray  #: [A, M] bool, part of the image outside the box is not certainly failed
    certainly_failed: np.ndarray  #: [M] bool, g < 0 on the whole cell
    certainly_safe: np.ndarray  #: [M] bool, g >= 0 on the whole cell
    seconds: float = 0.0


def cell_images(system, cells: Cells) -> CellImages:
    """Interval images of every cell under every action (chunked over cells)."""
    t0 = time.perf_counter()
    A, M, d = system.n_actions, cells.size, cells.ndim
    first = np.empty((A, M, d), np.int32)
    last = np.empty((A, M, d), np.int32)
    inside = np.empty((A, M), bool)
    outside = np.empty((A, M), bool)
    failed = np.empty(M, bool)
    safe = np.empty(M, bool)
    for s in range(0, M, _CHUNK):
        check_interrupt()
        e = min(M, s + _CHUNK)
        lo, hi = cells.widen_periodic(*cells.boxes(s, e))
        glo, ghi = box_margin(system, lo, hi)
        failed[s:e], safe[s:e] = ghi < 0, glo >= 0
        for a in range(A):
            ilo, ihi = cells.widen_periodic(*box_image(system, lo, hi, a))
            f, l = cells.index_range(ilo, ihi)
            first[a, s:e], last[a, s:e] = f, l
            inside[a, s:e] = cells.inside(ilo, ihi)
            outside[a, s:e] = _outside_may_survive(system, cells, ilo, ihi) & ~inside[a, s:e]
    return CellImages(first, last, inside, outside, failed, safe, time.perf_counter() - t0)


def _outside_may_survive(system, cells: Cells, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether the part of each box outside the grid box may contain a state that has not failed.

    The outside part is the union of the slabs beyond each face the box crosses; it is certainly failed if the
    margin is negative on every such slab."""
    low, high = np.asarray(cells.low), np.asarray(cells.high)
    may = np.zeros(len(lo), bool)
    for k in range(cells.ndim):
        if cells.periodic[k]:  # nothing is outside along a periodic axis
            continue
        for side in (0, 1):
            crosses = lo[:, k] < low[k] if side == 0 else hi[:, k] > high[k]
            if not crosses.any():
                continue
            slo, shi = lo[crosses].copy(), hi[crosses].copy()
            if side == 0:
                shi[:, k] = np.nextafter(low[k], -np.inf)
            else:
                slo[:, k] = np.nextafter(high[k], np.inf)
            _, ghi = box_margin(system, slo, shi)
            may[np.flatnonzero(crosses)[ghi >= 0]] = True
    return may


def _summed_area(mask: np.ndarray, periodic=()) -> np.ndarray:
    """Summed-area table of a boolean cell mask, padded with a leading zero on every axis; a periodic axis is
    tiled twice, so a range that wraps is one contiguous range of the doubled axis."""
    for k, p in enumerate(periodic):
        if p:
            mask = np.concatenate([mask, mask], axis=k)
    d = mask.ndim
    sat = np.zeros(tuple(n + 1 for n in mask.shape), np.int64)
    sat[(slice(1, None),) * d] = mask
    for k in range(d):
        np.cumsum(sat, axis=k, out=sat)
    return sat


class _BoxQueries:
    """Summed-area lookups of the image boxes of one action, precomputed once: counting the marked cells in every
    image box is then 2^d gathers and a signed sum per box."""

    def __init__(self, shape, first: np.ndarray, last: np.ndarray, periodic=()):
        d = len(shape)
        n = np.asarray(shape) * (1 + np.asarray(periodic or (False,) * d, dtype=int))  # periodic: doubled
        sat_shape = tuple(int(k) + 1 for k in n)
        strides = np.array([int(np.prod(sat_shape[k + 1 :])) for k in range(d)])
        lo = np.clip(first, 0, n)  # SAT index of the first cell
        hi = np.maximum(np.clip(last + 1, 0, n), lo)  # SAT index one past the last cell
        corners = list(itertools.product((0, 1), repeat=d))
        self.index = np.stack([sum(np.where(c[k], hi[:, k], lo[:, k]) * strides[k] for k in range(d))
                               for c in corners]).astype(np.int64)
        self.sign = np.array([(-1) ** (d - sum(c)) for c in corners], np.int64)[:, None]

    def counts(self, sat: np.ndarray) -> np.ndarray:
        """Marked cells in every image box: ``Σ_c sign_c · SAT[index_c]`` (exact integers), on every core (on
        one for a few boxes)."""
        with serial_below(self.index.shape[1]):  # the loop runs over the boxes
            return signed_gather_sum(sat.reshape(-1), self.index, self.sign[:, 0])


@njit(parallel=True, cache=True)
def signed_gather_sum(table, index, sign):
    """``out[m] = Σ_c sign[c] · table[index[c, m]]`` (integers, so exact): the summed-area lookups of the
    containment test, without the ``[C, M]`` temporary."""
    C, M = index.shape
    out = np.empty(M, table.dtype)
    for m in prange(M):
        acc = 0
        for c in range(C):
            acc += sign[c] * table[np.uint64(index[c, m])]
        out[m] = acc
    return out


@dataclass
class ViabilityKernel:
    """Inner and outer viability kernels of one system on one set of cells (stored by
    :mod:`hjverify.io.viability`)."""

    system: object
    cells: Cells
    horizon: object  #: iterations asked for (an int, or FOREVER: to the fixed points)
    inner_level: np.ndarray  #: [*shape] int32: the cell is safe for this many steps (INVARIANT: for ever)
    inner_action: np.ndarray  #: [*shape] int16: an action that keeps the cell in the kernel at its level
    outer_removed: np.ndarray  #: [*shape] int32: every state of the cell fails within this many steps (NEVER)
    inner_iterations: int
    outer_iterations: int
    inner_converged: bool  #: the inner iteration reached its fixed point (an invariant set)
    outer_converged: bool
    seconds: float
    info: dict = field(default_factory=dict)

    @property
    def invariant_fraction(self) -> float:
        return float(np.mean(self.inner_level == INVARIANT))

    def safe_for(self, states: np.ndarray, horizon) -> np.ndarray:
        """States proven safe for ``horizon`` steps (an int or FOREVER) by a kept cell that contains them."""
        need = INVARIANT if horizon is FOREVER else int(horizon)
        levels = self._at(states, self.inner_level, -1)
        return np.any(levels >= need, axis=1)

    def refuted_within(self, states: np.ndarray) -> np.ndarray:
        """Per state, the smallest step by which every action sequence has failed (−1 where not proven)."""
        removed = self._at(states, self.outer_removed, NEVER)
        removed = np.where(removed == NEVER, np.iinfo(np.int32).max, removed)
        best = removed.min(axis=1)
        return np.where(best == np.iinfo(np.int32).max, -1, best).astype(np.int32)

    def policy_action(self, state: np.ndarray, horizon_left=FOREVER) -> int | None:
        """The recorded action of a kept cell containing ``state`` whose level covers ``horizon_left`` (an int or
        FOREVER); None if there is none."""
        need = INVARIANT if horizon_left is FOREVER else int(horizon_left)
        for c in self.cells.containing(np.asarray(state, np.float64)[None])[0]:
            if c >= 0 and self.inner_level.reshape(-1)[c] >= need:
                return int(self.inner_action.reshape(-1)[c])
        return None

    def _at(self, states, table, missing):
        idx = self.cells.containing(np.asarray(states, np.float64).reshape(-1, self.cells.ndim))
        return np.where(idx >= 0, table.reshape(-1)[np.maximum(idx, 0)], missing)

    def summary(self) -> dict:
        return {
            "system": self.system.name,
            "cells": list(self.cells.shape),
            "horizon": None if self.horizon is FOREVER else self.horizon,
            "inner_iterations": self.inner_iterations,
            "inner_converged": self.inner_converged,
            "invariant_fraction": self.invariant_fraction,
            "inner_fraction_at_horizon": float(np.mean(
                self.inner_level >= (INVARIANT if self.horizon is FOREVER else self.horizon))),
            "outer_iterations": self.outer_iterations,
            "outer_converged": self.outer_converged,
            "outer_removed_fraction": float(np.mean(self.outer_removed != NEVER)),
            "seconds": self.seconds,
        }


def _inner(images: CellImages, queries, shape, horizon, periodic=()):
    A = images.first.shape[0]
    kept = images.certainly_safe.reshape(shape).copy()
    level = np.where(kept, 0, -1).astype(np.int64).reshape(-1)
    action = np.full(kept.size, -1, np.int16)
    vol = np.prod(np.maximum(images.last - images.first + 1, 0), axis=-1)  # [A, M]
    it, converged = 0, False
    while horizon is FOREVER or it < horizon:
        ok_any = np.zeros(kept.size, bool)
        best = np.full(kept.size, -1, np.int16)
        check_interrupt()
        sat = _summed_area(kept, periodic)
        for a in range(A):
            ok = images.inside[a] & (queries[a].counts(sat) == vol[a])
            best = np.where(ok & ~ok_any, a, best)
            ok_any |= ok
        new = kept.reshape(-1) & ok_any
        it += 1
        level[new] = it
        action[new] = best[new]
        if np.array_equal(new, kept.reshape(-1)):
            converged = True
            break
        kept = new.reshape(shape)
    if converged:
        level[kept.reshape(-1)] = INVARIANT
    return level.astype(np.int32).reshape(shape), action.reshape(shape), it, converged


def _outer(images: CellImages, queries, shape, horizon, periodic=()):
    A = images.first.shape[0]
    alive = ~images.certainly_failed.reshape(shape)
    removed = np.where(alive.reshape(-1), NEVER, 0).astype(np.int32)
    it, converged = 0, False
    while horizon is FOREVER or it < horizon:
        survive = np.zeros(alive.size, bool)
        check_interrupt()
        sat = _summed_area(alive, periodic)
        for a in range(A):
            survive |= images.outside_may_survive[a] | (queries[a].counts(sat) > 0)
        new = alive.reshape(-1) & survive
        it += 1
        removed[alive.reshape(-1) & ~new] = it
        if np.array_equal(new, alive.reshape(-1)):
            converged = True
            break
        alive = new.reshape(shape)
    return removed.reshape(shape), it, converged


def viability_kernel(system, cells: Cells, horizon=FOREVER, images: CellImages | None = None) -> ViabilityKernel:
    """Inner and outer viability kernels of ``system`` on ``cells``, iterated ``horizon`` times (an int) or to their
    fixed points (FOREVER)."""
    t0 = time.perf_counter()
    if cells.ndim != system.state_dim:
        raise InputError(f"cells have {cells.ndim} axes, {system.name} has {system.state_dim} states", param="cells")
    images = images or cell_images(system, cells)
    queries = [_BoxQueries(cells.shape, images.first[a], images.last[a], cells.periodic)
               for a in range(system.n_actions)]
    level, action, it_in, conv_in = _inner(images, queries, cells.shape, horizon, cells.periodic)
    removed, it_out, conv_out = _outer(images, queries, cells.shape, horizon, cells.periodic)
    return ViabilityKernel(system, cells, horizon, level, action, removed, it_in, it_out, conv_in, conv_out,
                      time.perf_counter() - t0, info={"image_seconds": images.seconds})


__all__ = ["INVARIANT", "NEVER", "CellImages", "Cells", "ViabilityKernel", "cell_images", "signed_gather_sum",
           "viability_kernel"]
