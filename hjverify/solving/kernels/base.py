"""The interface every sweep kernel implements (:class:`SweepKernel`) and the tables they share.

A sweep kernel computes the grid operator ``T_γ`` (:mod:`hjverify.solving.bellman`) on one grid: it builds its
tables once, and :meth:`SweepKernel.make_step` returns the sweep ``v -> (T v, ‖T v − v‖∞, safe set unchanged)``.
Values live in the kernel's internal layout between :meth:`~SweepKernel.to_internal` and
:meth:`~SweepKernel.to_natural`. Two families implement it: the JAX kernels (:mod:`.jax`, devices and sharding)
and the compiled CPU kernels (:mod:`.cpu`, host arrays). Every kernel applies
:data:`hjverify.solving.solver.SUCCESSOR_RULE` identically and agrees with the reference operator to float rounding
(tests); the tables are built in chunks of nodes (:func:`scan_successors`), so peak memory stays near the tables'
own size, and :meth:`SweepKernel.estimate_bytes` predicts it before anything is allocated.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

import numpy as np

from ...errors import InputError
from ..grid import Grid
from ..interpolation import corners, stencil

CHUNK = 1 << 18  #: nodes per chunk when building tables


class SweepKernel(ABC):
    """``T_γ`` on one grid. Subclasses set :attr:`name` and the capability flags, and implement the abstract
    methods; the solver reads nothing else."""

    name: ClassVar[str] = "?"  #: the registry name (``SolverSettings.kernel``)
    shardable: ClassVar[bool] = False  #: supports ``devices > 1`` (:meth:`shard`)
    gauss_seidel: ClassVar[bool] = False  #: supports ``ordering="gauss-seidel"`` (:meth:`make_gauss_seidel_step`)
    multistep: ClassVar[bool] = False  #: supports ``steps > 1``
    #: values are host numpy arrays (``to_internal`` converts any array it is given); else JAX arrays
    host_arrays: ClassVar[bool] = False

    system: object  #: the system
    grid: Grid  #: the grid
    gamma: float  #: the discount
    steps: int  #: steps per backup
    box_exit: np.ndarray  #: [N] bool: some successor of the node leaves the box without having failed

    def __init__(self, system, grid: Grid, gamma: float, dtype: str = "float32", steps: int = 1):
        self.check_applicable(system, grid)
        if steps != 1 and not self.multistep:
            raise InputError(f"kernel {self.name!r} backs up one step at a time; use kernel 'multistep' for "
                             f"steps = {steps}", param="steps")
        self.system, self.grid, self.gamma, self.steps = system, grid, float(gamma), int(steps)

    @classmethod
    def check_applicable(cls, system, grid: Grid) -> None:
        """Raise :class:`InputError` if this kernel cannot run ``system`` on ``grid`` (default: it can)."""
        return None

    @classmethod
    @abstractmethod
    def estimate_bytes(cls, system, grid: Grid, dtype: str, transient: bool = True, steps: int = 1) -> int:
        """Bytes the tables and the iteration need; ``transient``: with the build's and the verification's
        temporary memory."""

    @abstractmethod
    def initial(self):
        """``V_0 = g`` in the internal layout."""

    @abstractmethod
    def to_internal(self, v):
        """Flat values in natural (C) node order -> the internal layout."""

    @abstractmethod
    def to_natural(self, v):
        """Inverse of :meth:`to_internal` (flat, natural node order)."""

    @abstractmethod
    def margin_bound(self) -> float:
        """``max |g|`` over the nodes: every iterate of ``T`` lies in ``[−max |g|, max |g|]``."""

    @abstractmethod
    def apply(self, v):
        """``T v`` in the internal layout."""

    @abstractmethod
    def make_step(self):
        """A function ``v -> (T v, ‖T v − v‖∞, safe set unchanged)`` in the internal layout."""

    def make_gauss_seidel_step(self):
        """A function like :meth:`make_step` whose sweep updates blocks of nodes in place (same fixed point and
        a-posteriori bound). Kernels with ``gauss_seidel = True`` override it."""
        raise InputError(f"kernel {self.name!r} has no Gauss–Seidel sweep; use kernel 'gather'", param="kernel")

    def shard(self, n_devices: int):
        """Spread the tables over ``n_devices`` devices. Kernels with ``shardable = True`` override it."""
        raise InputError(f"kernel {self.name!r} cannot be sharded; use kernel 'gather'", param="kernel")

    def q_values(self, v):
        """Per-action ``Q(s, a)``, ``[A, N]``, where the kernel can give them."""
        raise InputError(f"kernel {self.name!r} computes whole sweeps only; use the gather operator for "
                         "per-action values", param="kernel")


# ---------------------------------------------------------------------------------------------------------
# Tables every kernel builds from


def x64_context(dtype: str):
    """Context in which JAX computes in float64 when ``dtype`` is ``"float64"`` (a no-op otherwise)."""
    if dtype != "float64":
        return contextlib.nullcontext()
    import jax

    return jax.enable_x64(True)


def chunk_states(grid: Grid, start: int, stop: int) -> np.ndarray:
    """Nodes ``start..stop`` (flat order), with exactly the coordinates of ``grid.axes``."""
    idx = np.unravel_index(np.arange(start, stop), grid.shape)
    axes = grid.axes
    return np.stack([axes[k][idx[k]] for k in range(grid.ndim)], axis=-1)


def strides(shape) -> np.ndarray:
    """Flat-index strides of a C-ordered array of ``shape``."""
    return np.array([int(np.prod(shape[k + 1 :])) for k in range(len(shape))], dtype=np.int64)


def node_margin(system, grid: Grid) -> np.ndarray:
    """The margin ``g`` at every node, flat ``[N]`` float64, computed chunk by chunk."""
    out = np.empty(grid.size)
    for s in range(0, grid.size, CHUNK):
        e = min(grid.size, s + CHUNK)
        out[s:e] = system.margin(chunk_states(grid, s, e), xp=np)
    return out


class Successors(NamedTuple):
    """What every kernel knows about the successors of the nodes (host arrays, flat node order)."""

    interp: np.ndarray  #: [A, N] bool: the successor has not failed and lies in the grid box (interpolated)
    fixed: np.ndarray  #: [A, N]: the value used where it does not (SUCCESSOR_RULE)
    g: np.ndarray  #: [N] float64: margin of the nodes
    exit_value: float  #: value of a successor that leaves the box without having failed
    box_exit: np.ndarray  #: [N] bool: some successor leaves the box with g ≥ 0


def scan_successors(system, grid: Grid, dtype: str, visit=None) -> Successors:
    """One pass over the nodes and actions in chunks. ``visit(a, start, stop, lower, frac)`` (optional) sees the
    interpolation stencil of every chunk, so a kernel can fill its own tables in the same pass."""
    A, N = system.n_actions, grid.size
    g = node_margin(system, grid)
    exit_value = -float(np.max(np.abs(g)))
    interp = np.empty((A, N), bool)
    fixed = np.empty((A, N), dtype)
    box_exit = np.zeros(N, bool)
    for s in range(0, N, CHUNK):
        e = min(N, s + CHUNK)
        states = chunk_states(grid, s, e)
        for a in range(A):
            nxt = np.asarray(system.step(states, a, xp=np), dtype=np.float64)
            lower, frac, inside = stencil(grid, nxt)
            gn = np.asarray(system.margin(nxt, xp=np))
            interp[a, s:e] = inside & (gn >= 0)  # failure is terminal (SUCCESSOR_RULE)
            fixed[a, s:e] = np.where(gn < 0, gn, exit_value)
            box_exit[s:e] |= ~inside & (gn >= 0)
            if visit is not None:
                visit(a, s, e, lower, frac)
    return Successors(interp, fixed, g, exit_value, box_exit)


def corner_offsets(grid: Grid) -> np.ndarray:
    """``[W, 2^d]`` int64: the flat offset of each cell corner from the cell's lower corner, for each wrap code
    ``w`` (bit ``j`` set: the cell is the last one along the ``j``-th periodic axis, whose upper corner is node 0
    of that axis). Without periodic axes ``W = 1``."""
    st = strides(grid.shape)
    per = [k for k, p in enumerate(grid.periodic) if p]
    out = np.zeros((1 << len(per), 1 << grid.ndim), np.int64)
    for w in range(out.shape[0]):
        wrapped = {k for j, k in enumerate(per) if (w >> j) & 1}
        for ci, c in enumerate(corners(grid.ndim)):
            out[w, ci] = sum(ck * (-(grid.shape[k] - 1) * st[k] if k in wrapped else st[k]) for k, ck in enumerate(c))
    return out


def wrap_codes(grid: Grid, lower: np.ndarray) -> np.ndarray:
    """``uint8 [...]``: the wrap code (see :func:`corner_offsets`) of the cells with lower corners ``lower``."""
    code = np.zeros(lower.shape[:-1], np.uint8)
    for j, k in enumerate(k for k, p in enumerate(grid.periodic) if p):
        code |= (lower[..., k] == grid.shape[k] - 1).astype(np.uint8) << np.uint8(j)
    return code


def gather_tables(system, grid: Grid, dtype: str):
    """``(successors, base [A, N] int32, frac [A, d, N], wrap [A, N] uint8 or None)``: the flat lower corner of
    every successor's cell and its position in the cell, the tables of the gather kernels; ``wrap`` (periodic
    grids only) holds each cell's wrap code, the row of :func:`corner_offsets` its corners use."""
    A, N, d = system.n_actions, grid.size, grid.ndim
    st = strides(grid.shape)
    top = N - 1 - (0 if grid.any_periodic else int(st.sum()))  # largest lower-corner index of a cell
    base = np.empty((A, N), np.int32)
    frac_t = np.empty((A, d, N), dtype)
    wrap = np.zeros((A, N), np.uint8) if grid.any_periodic else None

    def visit(a, s, e, lower, frac):
        base[a, s:e] = np.clip((lower * st).sum(-1), 0, top)
        frac_t[a, :, s:e] = frac.T
        if wrap is not None:
            wrap[a, s:e] = wrap_codes(grid, lower)

    succ = scan_successors(system, grid, dtype, visit)
    return succ, base, frac_t, wrap


__all__ = ["CHUNK", "SweepKernel", "Successors", "chunk_states", "corner_offsets", "gather_tables", "node_margin",
           "scan_successors", "strides", "wrap_codes", "x64_context"]
