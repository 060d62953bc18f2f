"""The JAX sweep kernels: ``T_γ`` computed four ways (and its m-step variant), on any JAX device; the path for GPUs
and for sharding. Each is a :class:`JaxKernel` (a :class:`~hjverify.solving.kernels.base.SweepKernel`) registered in
:mod:`hjverify.solving.kernels.registry`.

* ``gather`` — the straightforward reference: per node and action, the ``2^d`` cell corners are gathered and
  weighted by products of per-axis fractions recomputed every sweep; the per-action values are stacked and
  maximised. It supports sharding and Gauss–Seidel ordering.
* ``fused`` — the general fast path for systems without special structure (the kart): the gather's tables, with
  the successor rule and the max over actions folded into one pass per action (no ``[A, N]`` intermediate).
* ``weights`` — the ``2^d`` corner indices and weights computed once (a sweep is ``2^d`` gathers and
  multiply-adds per node and action); correct, but slower than the gather on CPU (``2^d`` times more table
  memory).
* ``multistep`` — m-step backups over all ``A^m`` action sequences with exact intermediate states, interpolating
  only at the m-th (``SolverSettings.steps``): m times fewer interpolations, less numerical diffusion.
* ``separable`` — CartPole's structure (:mod:`.structure`): a 4-point stencil on the (θ, θ̇) plane and two
  2-point shifts along ẋ and x: 8 reads per node instead of 16 gathers, on contiguous data.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import ClassVar, NamedTuple

import numpy as np

from ...errors import InputError
from ..bellman import safety_backup
from ..grid import Grid
from ..interpolation import corner_weight, corners, stencil
from .base import (
    CHUNK,
    Successors,
    SweepKernel,
    chunk_states,
    corner_offsets,
    gather_tables,
    node_margin,
    scan_successors,
    strides,
    wrap_codes,
)
from .structure import check_separable, plane_stencil, tau_x

# ---------------------------------------------------------------------------------------------------------
# Small pieces every kernel uses


def _sweep_result(v, vn):
    """What one sweep reports: the new values, the sup-norm change and whether the safe set is unchanged."""
    import jax.numpy as jnp

    return vn, jnp.max(jnp.abs(vn - v)), jnp.all((vn > 0) == (v > 0))


def _best(values: Iterable):
    """Running maximum over the actions' values (no ``[A, N]`` stack is materialised)."""
    import jax.numpy as jnp

    best = None
    for val in values:
        best = val if best is None else jnp.maximum(best, val)
    return best


def _interp_gather(v, base, frac, offsets: np.ndarray, wrap=None):
    """Multilinear interpolation of flat ``v`` at cells ``base`` (flat lower corners) with fractions ``frac``
    ``[d, M]``: the ``2^d`` corners gathered one by one, weighted by products of per-axis fractions. ``offsets``
    is :func:`~.base.corner_offsets`; ``wrap`` (periodic grids) picks each cell's row of it."""
    import jax.numpy as jnp

    acc = None
    for ci, c in enumerate(corners(frac.shape[0])):
        off = int(offsets[0, ci]) if wrap is None else jnp.asarray(offsets[:, ci])[wrap]
        term = corner_weight(frac, c) * jnp.take(v, base + off, mode="clip")
        acc = term if acc is None else acc + term
    return acc


# ---------------------------------------------------------------------------------------------------------
# The operators


class JaxKernel(SweepKernel):
    """T_γ on one grid as JAX functions of ``(tables, v)``; ``v`` is the flat value vector in the kernel's
    internal layout. Subclasses set :attr:`name`, build their :attr:`tables` (a NamedTuple of arrays whose last
    axis is the node axis) and implement :meth:`raw_next`."""

    #: bytes of kernel-specific tables per node and action, as a function of (state dim, dtype itemsize)
    _table_bytes: ClassVar = staticmethod(lambda d, b: 0)
    #: bytes of intermediates per node and action while a sweep runs
    _work_bytes: ClassVar = staticmethod(lambda d, b: 0)

    pad = 0  #: nodes appended so that the node axis divides evenly across devices

    def __init__(self, system, grid: Grid, gamma: float, dtype: str = "float32", steps: int = 1):
        import jax
        import jax.numpy as jnp

        super().__init__(system, grid, gamma, dtype, steps)
        succ, tables = self._build(system, grid, dtype)
        self.box_exit = succ.box_exit
        self.tables = jax.tree.map(jnp.asarray, tables)

    # -- construction ---------------------------------------------------------------------------------------
    def _build(self, system, grid: Grid, dtype: str) -> tuple[Successors, tuple]:
        """``(successors, tables)``: the scan of the successors and this kernel's tables (host arrays)."""
        raise NotImplementedError

    @classmethod
    def estimate_bytes(cls, system, grid: Grid, dtype: str, transient: bool = True, steps: int = 1) -> int:
        """Bytes the tables and the iteration need (device arrays, plus the build's transient host memory)."""
        A, N, d = system.n_actions ** int(steps), grid.size, grid.ndim
        b = np.dtype(dtype).itemsize
        per_node = A * (1 + b) + b + 1 + 4 * b  # interp, fixed, g, box_exit, v / v_new / residual work
        per_node += A * (cls._table_bytes(d, b) + cls._work_bytes(d, b) + (1 if grid.any_periodic else 0))
        extra = CHUNK * (d * 8 * 6 + 64) if transient else 0
        return int(N * per_node + extra)

    # -- layout ---------------------------------------------------------------------------------------------
    def to_internal(self, v):
        import jax.numpy as jnp

        if self.pad:
            v = jnp.concatenate([v, jnp.zeros(self.pad, v.dtype)])
            return self._put(v, self._vec_sharding)
        return v

    def to_natural(self, v):
        return v[: self.grid.size] if self.pad else v

    def initial(self):
        """``V_0 = g`` in the internal layout."""
        return self.tables.g

    def margin_bound(self) -> float:
        """``max |g|`` over the nodes: every iterate of T lies in ``[−max |g|, max |g|]``."""
        import jax.numpy as jnp

        return float(jnp.max(jnp.abs(self.tables.g)))

    def shard(self, n_devices: int):
        """Spread the per-node tables (the bulk of the memory) over ``n_devices`` JAX devices.

        The node axis is padded to a multiple of the device count (padded nodes have g = 0, a fixed successor
        value 0, and stay 0). XLA inserts the collectives the gathers need. Where the devices belong to several
        processes (``jax.distributed``), every process holds the whole table on host and fills only its own
        shards from it, so the global arrays are the same bytes as on one process.
        """
        import jax
        import jax.numpy as jnp
        from jax.sharding import Mesh, NamedSharding
        from jax.sharding import PartitionSpec as P

        if not self.shardable:
            return super().shard(n_devices)
        devs = jax.devices()[:n_devices]
        if len(devs) < n_devices:
            raise InputError(f"asked to shard over {n_devices} devices but JAX sees {len(jax.devices())}",
                             param="devices")
        mesh = Mesh(np.array(devs), ("nodes",))
        self.pad = (-self.grid.size) % n_devices
        self._vec_sharding = NamedSharding(mesh, P("nodes"))

        def put_global(a, sharding):  # a: the same full array in every process; each fills its own shards
            host = np.asarray(a)
            return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

        self._put = jax.device_put if self._vec_sharding.is_fully_addressable else put_global

        def place(a):
            axis = a.ndim - 1  # the node axis is last in every table
            if self.pad:
                widths = [(0, 0)] * a.ndim
                widths[axis] = (0, self.pad)
                a = jnp.pad(a, widths, constant_values=0)
            return self._put(a, NamedSharding(mesh, P(*([None] * axis), "nodes")))

        self.tables = jax.tree.map(place, self.tables)
        return self

    # -- the operator ---------------------------------------------------------------------------------------
    def raw_next(self, v, t, a: int):
        """Interpolated ``V(f(s, a))`` at every node (ignoring the successor rule), internal layout."""
        raise NotImplementedError(f"kernel {self.name!r} defines apply() directly")

    def next_value(self, v, t, a: int):
        """``V(f(s, a))`` with the successor rule applied."""
        import jax.numpy as jnp

        return jnp.where(t.interp[a], self.raw_next(v, t, a), t.fixed[a])

    def next_values(self, v, t=None):
        """``V(f(s, a))`` for every action, ``[A, N]``."""
        import jax.numpy as jnp

        t = self.tables if t is None else t
        return jnp.stack([self.next_value(v, t, a) for a in range(self.system.n_actions)])

    def q_values(self, v, t=None):
        """``Q(s, a) = (1 − γ)·g + γ·min{g, V(f(s, a))}``, ``[A, N]``."""
        t = self.tables if t is None else t
        return safety_backup(t.g[None, :], self.next_values(v, t), self.gamma)

    def apply(self, v, t=None):
        """``T v``: the per-action values stacked, then maximised (the straightforward form)."""
        t = self.tables if t is None else t
        return safety_backup(t.g, self.next_values(v, t).max(axis=0), self.gamma)

    def make_step(self):
        """A function ``v -> (T v, ‖T v − v‖∞, safe set unchanged)`` in the internal layout (jitted)."""
        import jax

        f = jax.jit(lambda t, v: _sweep_result(v, self.apply(v, t)))
        return lambda v: f(self.tables, v)


class GatherTables(NamedTuple):
    interp: object  #: [A, N] bool
    fixed: object  #: [A, N]
    g: object  #: [N]
    base: object  #: [A, N] int32, flat index of the successor cell's lower corner
    frac: object  #: [A, d, N], position of the successor inside its cell
    wrap: object = None  #: [A, N] uint8 wrap code of the cell (periodic grids only)


class GatherOperator(JaxKernel):
    name = "gather"
    shardable = True
    gauss_seidel = True
    _table_bytes = staticmethod(lambda d, b: 4 + d * b)

    def _build(self, system, grid, dtype):
        succ, base, frac, wrap = gather_tables(system, grid, dtype)
        self._offsets = corner_offsets(grid)
        return succ, GatherTables(succ.interp, succ.fixed, succ.g.astype(dtype), base, frac, wrap)

    def raw_next(self, v, t, a):
        return _interp_gather(v, t.base[a], t.frac[a], self._offsets, None if t.wrap is None else t.wrap[a])

    def make_gauss_seidel_step(self):
        """One in-place (block Gauss–Seidel) sweep: the nodes are updated one first-axis slice at a time, each
        slice reading the values already updated in this sweep; the order alternates forward / backward.

        Each block update is T restricted to the block, so the sweep is a monotone γ-contraction with the same
        fixed point, and the a-posteriori bound γ/(1−γ)·‖V_k − V_{k−1}‖∞ still bounds ‖V_k − V*‖∞.
        """
        import jax
        import jax.numpy as jnp

        n_blocks = self.grid.shape[0]
        size = self.grid.size // n_blocks

        def block_update(t, v, b):
            block = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, b * size, size, axis=-1), t)
            best = _best(
                jnp.where(block.interp[a], self.raw_next(v, block, a), block.fixed[a])
                for a in range(self.system.n_actions)
            )
            return jax.lax.dynamic_update_slice_in_dim(v, safety_backup(block.g, best, self.gamma), b * size, axis=0)

        @jax.jit
        def sweep(t, v, forward):
            def body(i, w):
                return block_update(t, w, jnp.where(forward, i, n_blocks - 1 - i))

            return _sweep_result(v, jax.lax.fori_loop(0, n_blocks, body, v))

        count = {"k": 0}

        def step(v):
            count["k"] += 1
            return sweep(self.tables, v, count["k"] % 2 == 1)

        return step


class FusedGatherOperator(GatherOperator):
    """The general fast path: the gather's tables, with the successor rule and the max over actions folded into
    one pass per action (no ``[A, N]`` intermediate is materialised)."""

    name = "fused"
    gauss_seidel = False

    def apply(self, v, t=None):
        t = self.tables if t is None else t
        return safety_backup(t.g, _best(self.next_value(v, t, a) for a in range(self.system.n_actions)), self.gamma)


class WeightsTables(NamedTuple):
    interp: object  #: [A, N] bool
    fixed: object  #: [A, N]
    g: object  #: [N]
    idx: object  #: [A, 2^d, N] int32, flat index of every corner
    w: object  #: [A, 2^d, N], tensor-product weight of every corner


class WeightsOperator(JaxKernel):
    name = "weights"
    _table_bytes = staticmethod(lambda d, b: (2**d) * (4 + b))

    def _build(self, system, grid, dtype):
        A, N, d = system.n_actions, grid.size, grid.ndim
        st = strides(grid.shape)
        cs = corners(d)
        offsets = corner_offsets(grid)
        top = N - 1 - (0 if grid.any_periodic else int(offsets.max()))
        idx = np.empty((A, len(cs), N), np.int32)
        w = np.empty((A, len(cs), N), dtype)

        def visit(a, s, e, lower, frac):
            base = np.clip((lower * st).sum(-1), 0, top)
            code = wrap_codes(grid, lower)
            for ci, c in enumerate(cs):
                idx[a, ci, s:e] = base + offsets[code, ci]
                w[a, ci, s:e] = corner_weight(frac.T, c)

        succ = scan_successors(system, grid, dtype, visit)
        return succ, WeightsTables(succ.interp, succ.fixed, succ.g.astype(dtype), idx, w)

    def raw_next(self, v, t, a):
        import jax.numpy as jnp

        C, N = t.idx.shape[1:]
        return jnp.sum(t.w[a] * jnp.take(v, t.idx[a].reshape(-1), mode="clip").reshape(C, N), axis=0)


class SeparableTables(NamedTuple):
    interp: object  #: [A, N] bool, internal layout
    fixed: object  #: [A, N], internal layout
    g: object  #: [N], internal layout
    p_idx: object  #: [A, 4, P] int32: (θ, θ̇)-plane stencil, flat plane indices of the 4 corners
    p_w: object  #: [A, 4, P]: their weights
    v_c: object  #: [K, A, P, 1, nv]: coefficient of each static ẋ shift
    x_c: object  #: [Kx, 1, nx, nv]: coefficient of each static x shift


class SeparableOperator(JaxKernel):
    """CartPole's factorised stencil. Values are kept internally as ``[θ, θ̇, x, ẋ]`` so that the (θ, θ̇)
    stencil gathers whole contiguous ``(x, ẋ)`` planes; the three stages run as separate compiled calls, since
    fused into one computation XLA re-computes the plane gathers inside every shifted read (measured 20x
    slower)."""

    name = "separable"
    _work_bytes = staticmethod(lambda d, b: 3 * b)  # intermediates of one action

    @classmethod
    def check_applicable(cls, system, grid):
        check_separable(system, grid)

    def _build(self, system, grid, dtype):
        succ = scan_successors(system, grid, dtype)
        nx, nv, nt, nw = grid.shape

        def internal(a):  # [..., N] in the natural (x, ẋ, θ, θ̇) order -> [..., N] in the (θ, θ̇, x, ẋ) order
            lead = a.shape[:-1]
            k = len(lead)
            perm = (*range(k), k + 2, k + 3, k, k + 1)
            return a.reshape(*lead, nx, nv, nt, nw).transpose(perm).reshape(*lead, -1)

        planes, self.v_shifts, self.x_shifts = _separable_tables(system, grid, dtype)
        tables = SeparableTables(internal(succ.interp), internal(succ.fixed), internal(succ.g.astype(dtype)), *planes)
        return succ, tables

    def to_internal(self, v):
        nx, nv, nt, nw = self.grid.shape
        return v.reshape(nx, nv, nt, nw).transpose(2, 3, 0, 1).reshape(-1)

    def to_natural(self, v):
        nx, nv, nt, nw = self.grid.shape
        return v.reshape(nt, nw, nx, nv).transpose(2, 3, 0, 1).reshape(-1)

    # -- stages ---------------------------------------------------------------------------------------------
    def _plane(self, t, v, a):
        nx, nv, nt, nw = self.grid.shape
        V = v.reshape(nt * nw, nx, nv)
        return sum(t.p_w[a, c][:, None, None] * V[t.p_idx[a, c]] for c in range(4))

    def _vshift(self, t, A, a):
        return sum(t.v_c[i, a] * S for i, S in enumerate(_shifted(A, self.v_shifts, 2)))

    def _xshift(self, t, B):
        return sum(t.x_c[i] * S for i, S in enumerate(_shifted(B, self.x_shifts, 1)))

    def raw_next(self, v, t, a):
        return self._xshift(t, self._vshift(t, self._plane(t, v, a), a)).reshape(-1)

    def make_step(self):
        import jax
        import jax.numpy as jnp

        plane = jax.jit(self._plane, static_argnums=2)
        vshift = jax.jit(self._vshift, static_argnums=2)

        def _x_combine(t, B, best, a):
            val = jnp.where(t.interp[a], self._xshift(t, B).reshape(-1), t.fixed[a])
            return val if best is None else jnp.maximum(best, val)

        x_combine = jax.jit(_x_combine, static_argnums=3)
        finish = jax.jit(lambda t, v, best: _sweep_result(v, safety_backup(t.g, best, self.gamma)))

        def step(v):
            t = self.tables
            best = None
            for a in range(self.system.n_actions):
                best = x_combine(t, vshift(t, plane(t, v, a), a), best, a)
            return finish(t, v, best)

        return step


def _separable_tables(system, grid: Grid, dtype: str):
    """``((p_idx, p_w, v_c, x_c), v_shifts, x_shifts)`` of the factorised stencil."""
    nx, nv, nt, nw = grid.shape
    ax = grid.axes
    h = grid.spacing
    plane, p_idx, p_w, nexts = plane_stencil(system, grid, dtype)
    v_lo, v_f = [], []
    for a in range(system.n_actions):
        nxt = nexts[a]
        # ẋ shift by Δẋ(θ,θ̇)/dẋ cells, per plane point, for every ẋ node
        u = np.arange(nv)[:, None] + (nxt[:, 1] / h[1])[None, :]  # [nv, P] continuous ẋ index of the successor
        lo = np.clip(np.floor(u), 0, nv - 2)
        v_lo.append(lo.astype(np.int64))
        v_f.append(np.clip(u - lo, 0, 1))
    # x shift by τẋ/dx cells, per ẋ node, for every x node (the same for every action)
    u = np.arange(nx)[:, None] + (tau_x(system, 0) * ax[1] / h[0])[None, :]  # [nx, nv]
    xlo = np.clip(np.floor(u), 0, nx - 2).astype(np.int64)
    xf = np.clip(u - xlo, 0, 1)
    # A 2-point interpolation at index lo(l) + {0, 1} with weights (1-f, f) is written as a sum of static
    # shifts: out[l] = sum_m c_m[l] * in[l + m], with c_m = (1-f)[lo-l == m] + f[lo+1-l == m]. Static shifts
    # are dense, fusable streaming operations; general gathers are not (on CPU they cost ~6x a copy).
    v_sh, v_c = _shift_coefficients(np.stack(v_lo) - np.arange(nv)[None, :, None], np.stack(v_f))
    x_sh, x_c = _shift_coefficients(xlo - np.arange(nx)[:, None], xf)
    tables = (
        p_idx,
        p_w,
        np.ascontiguousarray(v_c.transpose(0, 1, 3, 2)[:, :, :, None, :]).astype(dtype),
        x_c[:, None, :, :].astype(dtype),
    )
    return tables, v_sh, x_sh


def _shift_coefficients(m_lo: np.ndarray, f: np.ndarray):
    shifts = list(range(int(m_lo.min()), int(m_lo.max()) + 2))
    coef = np.stack([(1 - f) * (m_lo == m) + f * (m_lo + 1 == m) for m in shifts])
    keep = [i for i in range(len(shifts)) if np.any(coef[i] != 0)]
    return tuple(shifts[i] for i in keep), coef[keep]


def _shifted(X, shifts, axis):
    """``[X shifted by m along axis for m in shifts]`` (edge values repeated; their coefficients are 0)."""
    import jax
    import jax.numpy as jnp

    lo, hi = -min(min(shifts), 0), max(max(shifts), 0)
    n = X.shape[axis]
    parts = []
    if lo:
        parts.append(jnp.repeat(jax.lax.slice_in_dim(X, 0, 1, axis=axis), lo, axis=axis))
    parts.append(X)
    if hi:
        parts.append(jnp.repeat(jax.lax.slice_in_dim(X, n - 1, n, axis=axis), hi, axis=axis))
    Xp = jnp.concatenate(parts, axis=axis) if len(parts) > 1 else X
    return [jax.lax.slice_in_dim(Xp, lo + m, lo + m + n, axis=axis) for m in shifts]


class MultiStepTables(NamedTuple):
    interp: object  #: [S, N] bool: the m-th state of the sequence lies in the grid box (interpolated)
    fixed: object  #: [S, N]: the sequence's backed-up value where it left the box before step m
    g: object  #: [N]
    base: object  #: [S, N] int32, cell of the m-th state
    frac: object  #: [S, d, N]
    A: object  #: [S, N]: min over j < m of (B_j + γ^j g(s_j))
    B: object  #: [S, N]: Σ_{j<m} γ^j (1 − γ) g(s_j)
    wrap: object = None  #: [S, N] uint8 wrap code of the m-th state's cell (periodic grids only)


class MultiStepOperator(GatherOperator):
    """m-step backups over all ``A^m`` action sequences, interpolating only at the m-th state (a sequence ends with
    the successor rule's fixed value where a state fails or leaves the box).

    With ``b(g, v) = (1 − γ)g + γ·min{g, v} = min{g, (1 − γ)g + γv}``, the backup along a sequence with exact
    intermediate states ``s_0 … s_m`` is ``min{A, B + γ^m V(s_m)}`` with ``A = min_j (B_j + γ^j g(s_j))`` and
    ``B = Σ_{j<m} γ^j (1 − γ) g(s_j)`` (``B_j`` the partial sums); a sequence whose state leaves the grid box at step
    ``j`` takes the successor rule's fixed value there. The sweep is ``max`` over sequences: a monotone
    γ^m-contraction, the same continuous problem with m times fewer interpolations (less numerical diffusion).
    """

    name = "multistep"
    shardable = False
    gauss_seidel = False
    multistep = True
    _table_bytes = staticmethod(lambda d, b: 4 + d * b + 2 * b)

    def _build(self, system, grid, dtype):
        m, A0 = self.steps, system.n_actions
        S, N, d = A0**m, grid.size, grid.ndim
        gamma = self.gamma
        st = strides(grid.shape)
        top = N - 1 - (0 if grid.any_periodic else int(st.sum()))
        g_all = node_margin(system, grid)
        exit_value = -float(np.max(np.abs(g_all)))
        t = {k: np.empty((S, N), dtype) for k in ("fixed", "A", "B")}
        interp = np.empty((S, N), bool)
        base = np.zeros((S, N), np.int32)
        frac_t = np.zeros((S, d, N), dtype)
        wrap = np.zeros((S, N), np.uint8) if grid.any_periodic else None
        box_exit = np.zeros(N, bool)
        self._offsets = corner_offsets(grid)
        for s0 in range(0, N, CHUNK):
            e0 = min(N, s0 + CHUNK)
            start = chunk_states(grid, s0, e0)
            for sigma in range(S):
                acts = [(sigma // A0**j) % A0 for j in range(m)]
                x = start.copy()
                a_min = np.full(len(x), np.inf)
                b_sum = np.zeros(len(x))
                out = np.zeros(len(x), bool)
                fixed = np.zeros(len(x))
                power = 1.0
                for a in acts:
                    g = np.asarray(system.margin(x, xp=np))
                    live = ~out
                    a_min = np.where(live, np.minimum(a_min, b_sum + power * g), a_min)
                    b_sum = np.where(live, b_sum + power * (1.0 - gamma) * g, b_sum)
                    power *= gamma
                    x = np.where(live[:, None], np.asarray(system.step(x, a, xp=np), dtype=np.float64), x)
                    inside = grid.contains(x)
                    gn = np.asarray(system.margin(x, xp=np))
                    leave = live & (~inside | (gn < 0))  # left the box, or failed (terminal)
                    fx = np.where(gn < 0, gn, exit_value)
                    fixed = np.where(leave, np.minimum(a_min, b_sum + power * fx), fixed)
                    box_exit[s0:e0] |= leave & (gn >= 0)
                    out |= leave
                lower, frac, _ = stencil(grid, x)
                interp[sigma, s0:e0] = ~out
                t["fixed"][sigma, s0:e0] = fixed
                t["A"][sigma, s0:e0] = a_min
                t["B"][sigma, s0:e0] = b_sum
                base[sigma, s0:e0] = np.clip((lower * st).sum(-1), 0, top)
                frac_t[sigma, :, s0:e0] = frac.T
                if wrap is not None:
                    wrap[sigma, s0:e0] = wrap_codes(grid, lower)
        succ = Successors(interp, t["fixed"], g_all, exit_value, box_exit)
        tables = MultiStepTables(interp, t["fixed"], g_all.astype(dtype), base, frac_t, t["A"], t["B"], wrap)
        return succ, tables

    def apply(self, v, t=None):
        import jax.numpy as jnp

        t = self.tables if t is None else t
        power = self.gamma**self.steps

        def value(k):
            raw = _interp_gather(v, t.base[k], t.frac[k], self._offsets, None if t.wrap is None else t.wrap[k])
            return jnp.where(t.interp[k], jnp.minimum(t.A[k], t.B[k] + power * raw), t.fixed[k])

        return _best(value(k) for k in range(t.base.shape[0]))

    def q_values(self, v, t=None):
        raise InputError("an m-step operator has no one-step Q-values; use the gather operator of the solution",
                         param="steps")
