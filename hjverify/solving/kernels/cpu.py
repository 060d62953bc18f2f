"""Fused multi-core CPU sweeps (numba): one pass per sweep over the values, every core busy.

XLA on CPU runs the separable stencil's stages as separate passes over memory and the gather as ``2^d``
separate gathers, so the JAX kernels stay several times above the memory floor. These kernels compile the whole
sweep — successors, interpolation, successor rule, max over actions, backup, residual and safe-set check — into
one loop per node block, parallel over the blocks (``numba.prange``, one thread per core by default; set
``NUMBA_NUM_THREADS`` to change it; a grid under :data:`hjverify.cores.SERIAL_BELOW` nodes sweeps on one). The
JAX kernels remain the path for GPUs and for sharding.

* ``cpu-separable`` — CartPole's factorised stencil (:mod:`hjverify.solving.kernels.structure`) fused per
  (θ, θ̇) plane: the four corner planes are combined, shifted along ẋ and then along x while the plane stays in
  cache. Nothing per node is stored: the successor rule and the margin are rebuilt from tables over (x, ẋ) and
  over the (θ, θ̇) plane, so memory is the value arrays plus tables that grow with ``nx·nv`` and ``nθ·nθ̇`` only.
* ``cpu-gather`` — the general fused gather (kart, double integrator): the gather's tables, ``2^d`` corners,
  the successor rule and the max over actions in one loop per node.

Both support Gauss–Seidel ordering in place: blocks along the outer axis (θ planes / first-axis slices) are
updated one at a time, each reading the values already updated; to use every core, the blocks are grouped in
stripes at least as wide as the furthest any successor reaches along that axis, and the stripes are coloured
red / black, so stripes of one colour never read what another thread is writing. The result is deterministic and
each block update is ``T`` restricted to the block: a monotone γ-contraction with the same fixed point, and the
a-posteriori bound ``γ/(1−γ)·‖V_k − V_{k−1}‖∞`` still bounds the distance to it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ...cores import serial_below
from ...errors import InputError
from ..grid import Grid
from ..interpolation import stencil
from .base import SweepKernel, corner_offsets, gather_tables
from .structure import check_separable, plane_stencil

# ---------------------------------------------------------------------------------------------------------
# Compiled loops


@njit(cache=True)
def _sep_plane(p, v, out, t_pidx, t_pw, t_dv, t_pin, t_gpn, x_lo, x_f, x_run, x_live, alt_x, g_xn, g_node_x,
               g_node_p, v_axis, v_low, v_high, v_h, exit_value, gamma, gam, omg, one, bits, apl, bpl, best):
    """New values of plane ``p`` (flat ``[nv, nx]``: x innermost) into ``out``; returns (max |change|, safe set
    unchanged).

    Per action: where the (θ, θ̇) successor fails, every node takes its failed margin; where it leaves the box
    alive, the margin or the exit value; otherwise the four corner planes are combined (stage 1), shifted along ẋ
    (stage 2: whole x-rows with one weight each, by τ·ẍ(θ, θ̇, a)) and along x (stage 3: by τ·ẋ, a contiguous
    shifted read over the interior run ``x_run[j]`` of every row, element by element at its ends), in cache.
    """
    A = t_pidx.shape[0]
    nv = v_axis.shape[0]
    M = x_lo.shape[0]
    nx = M // nv
    nvm2 = nv - 2
    row = v[p]
    for k in range(M):
        best[k] = -np.inf
    for a in range(A):
        gp = t_gpn[a, p]
        if gp < 0.0:  # θ' fails: every successor has failed
            for k in range(M):
                val = min(g_xn[k], gp)
                b = best[k]
                best[k] = val if val > b else b
            continue
        if not t_pin[a, p]:  # (θ', θ̇') leaves the box alive
            for k in range(M):
                gn = min(g_xn[k], gp)
                val = gn if gn < 0.0 else exit_value
                b = best[k]
                best[k] = val if val > b else b
            continue
        r0, r1, r2, r3 = v[t_pidx[a, 0, p]], v[t_pidx[a, 1, p]], v[t_pidx[a, 2, p]], v[t_pidx[a, 3, p]]
        w0, w1, w2, w3 = t_pw[a, 0, p], t_pw[a, 1, p], t_pw[a, 2, p], t_pw[a, 3, p]
        for k in range(M):  # stage 1
            apl[k] = w0 * r0[k] + w1 * r1[k] + w2 * r2[k] + w3 * r3[k]
        dv = t_dv[a, p]
        for j in range(nv):
            vd = v_axis[j] + dv
            r = j * nx
            if not ((vd >= v_low) and (vd <= v_high)):  # ẋ' leaves the box: the row takes the rule's value
                for i in range(nx):
                    b = best[r + i]
                    val = alt_x[r + i]
                    best[r + i] = val if val > b else b
                continue
            u = (vd - v_low) / v_h
            lo = np.floor(u)
            if lo < 0.0:
                lo = 0.0
            elif lo > nvm2:
                lo = float(nvm2)
            f = u - lo
            if f < 0.0:
                f = 0.0
            elif f > 1.0:
                f = 1.0
            fw = one * f
            ew = one - fw
            q = int(lo) * nx
            # (every inner loop below indexes views from 0, so the compiler knows no index is negative and
            # vectorises; an offset index would be checked for Python's negative wrap-around element by element)
            lo_row, hi_row = apl[q : q + nx], apl[q + nx : q + 2 * nx]
            for i in range(nx):  # stage 2, one x-row
                bpl[i] = ew * lo_row[i] + fw * hi_row[i]
            i0, i1, m = x_run[j, 0], x_run[j, 1], x_run[j, 2]
            for i in range(nx):  # stage 3 at the ends of the row
                if i == i0:
                    break
                _x_node(r, i, x_lo, x_f, x_live, alt_x, bpl, best, one)
            n_run = i1 - i0
            src = bpl[i0 + m : i1 + m + 1]
            f_run, l_run = x_f[r + i0 : r + i1], x_live[r + i0 : r + i1]
            a_run, b_run = alt_x[r + i0 : r + i1], best[r + i0 : r + i1]
            for t in range(n_run):  # stage 3, the interior: x' lies in cell i + m
                fx = f_run[t]
                c = (one - fx) * src[t] + fx * src[t + 1]
                val = c if l_run[t] else a_run[t]
                b = b_run[t]
                b_run[t] = val if val > b else b
            for i in range(max(i1, i0), nx):
                _x_node(r, i, x_lo, x_f, x_live, alt_x, bpl, best, one)
    return _finish(row, out, best, g_node_x, g_node_p[p], gamma, gam, omg, apl, apl.view(bits.dtype))


@njit(inline="always")
def _x_node(r, i, x_lo, x_f, x_live, alt_x, bpl, best, one):
    k = r + i
    fx = x_f[k]
    q = x_lo[k]
    c = (one - fx) * bpl[q] + fx * bpl[q + 1]
    val = c if x_live[k] else alt_x[k]
    b = best[k]
    best[k] = val if val > b else b


@njit(inline="always")
def _finish(row, out, best, g_x, g_p, gamma, gam, omg, diff, bits):
    """``out = backup(g, best)`` with ``g = min(g_x, g_p)``; returns (max |out − row|, signs unchanged).

    The sup-norm is reduced over the integer bit patterns of the non-negative differences (ordered like the floats),
    which the compiler vectorises; a float max-reduction it does not."""
    n = out.shape[0]
    if gamma == 1.0:
        for k in range(n):
            gi = min(g_x[k], g_p)
            b = best[k]
            new = gi if gi < b else b
            out[k] = new
            diff[k] = abs(new - row[k])
    else:
        for k in range(n):
            gi = min(g_x[k], g_p)
            b = best[k]
            new = omg * gi + gam * (gi if gi < b else b)
            out[k] = new
            diff[k] = abs(new - row[k])
    top = bits[0]
    for k in range(n):
        x = bits[k]
        top = x if x > top else top
    flipped = False
    for k in range(n):
        flipped |= (out[k] > 0) != (row[k] > 0)
    bits[0] = top
    return diff[0], not flipped


@njit(parallel=True, cache=True)
def _sep_jacobi(v, vn, t_pidx, t_pw, t_dv, t_pin, t_gpn, x_lo, x_f, x_run, x_live, alt_x, g_xn, g_node_x, g_node_p,
                v_axis, v_low, v_high, v_h, exit_value, gamma, gam, omg, one, bits):
    P, M = v.shape
    chg = np.zeros(P)
    sm = np.ones(P, np.bool_)
    for p in prange(P):
        apl = np.empty(M, v.dtype)
        bpl = np.empty(M, v.dtype)
        best = np.empty(M, v.dtype)
        c, s = _sep_plane(p, v, vn[p], t_pidx, t_pw, t_dv, t_pin, t_gpn, x_lo, x_f, x_run, x_live, alt_x, g_xn,
                          g_node_x, g_node_p, v_axis, v_low, v_high, v_h, exit_value, gamma, gam, omg, one, bits,
                          apl, bpl, best)
        chg[p] = c
        sm[p] = s
    return chg.max(), sm.all()


@njit(parallel=True, cache=True)
def _sep_gauss_seidel(v, stripes, forward, t_pidx, t_pw, t_dv, t_pin, t_gpn, x_lo, x_f, x_run, x_live, alt_x, g_xn,
                      g_node_x, g_node_p, v_axis, v_low, v_high, v_h, exit_value, gamma, gam, omg, one, bits):
    """In place; ``stripes[s] = (first plane, stop plane)``; even stripes first (in parallel), then odd."""
    P, M = v.shape
    S = stripes.shape[0]
    chg = np.zeros(S)
    sm = np.ones(S, np.bool_)
    for colour in range(2):
        for s2 in prange((S - colour + 1) // 2):
            s = 2 * s2 + colour
            apl = np.empty(M, v.dtype)
            bpl = np.empty(M, v.dtype)
            best = np.empty(M, v.dtype)
            buf = np.empty(M, v.dtype)
            first, stop = stripes[s, 0], stripes[s, 1]
            for k in range(stop - first):
                p = first + k if forward else stop - 1 - k
                c, ok = _sep_plane(p, v, buf, t_pidx, t_pw, t_dv, t_pin, t_gpn, x_lo, x_f, x_run, x_live, alt_x,
                                   g_xn, g_node_x, g_node_p, v_axis, v_low, v_high, v_h, exit_value, gamma, gam, omg,
                                   one, bits, apl, bpl, best)
                v[p, :] = buf
                chg[s] = max(chg[s], c)
                sm[s] = sm[s] and ok
    return chg.max(), sm.all()


@njit(parallel=True, cache=True)
def _sep_box_exit(out, P, t_dv, t_pin, t_gpn, x_in, g_xn, v_axis, v_low, v_high):
    """``out`` (natural order ``[nx, nv, nθ, nθ̇]``, flat): some successor leaves the box without failing."""
    A = t_dv.shape[0]
    nv = v_axis.shape[0]
    nx = x_in.shape[0] // nv
    for p in prange(P):
        for a in range(A):
            for j in range(nv):
                vd = v_axis[j] + t_dv[a, p]
                for i in range(nx):
                    k = j * nx + i
                    inside = t_pin[a, p] and x_in[k] and vd >= v_low and vd <= v_high
                    if not inside and min(g_xn[k], t_gpn[a, p]) >= 0.0:
                        out[(i * nv + j) * P + p] = True


@njit(cache=True)
def _gather_block(first, stop, v, out, base, frac, wrap, g, offsets, gamma, gam, omg, one, bits, inf, in_place):
    """Nodes ``[first, stop)``: per action, every node's ``2^d`` corners and the successor rule, the running max
    in a block buffer, then the backup into ``out``; returns (max |change|, signs unchanged). ``in_place``
    (``out`` is ``v``): nothing of the block is written before all of it is computed. ``base < 0`` marks a
    successor that is not interpolated; its value (the successor rule's) is stored in ``frac[a, 0]``. The corner
    offsets are row ``wrap[a, n]`` of ``offsets`` (``[W, 2^d]``; periodic grids), row 0 where ``wrap`` is empty;
    they are unsigned, so a wrapped corner's negative offset adds modulo 2^64."""
    A, d = frac.shape[0], frac.shape[1]
    periodic = wrap.shape[1] > 0
    L = stop - first
    best = np.empty(L, v.dtype)
    for m in range(L):
        best[m] = -np.inf
    for a in range(A):
        for m in range(L):
            n = first + m
            b0 = base[a, n]
            if b0 >= 0:
                q = np.uint64(b0)  # unsigned: no per-read check for Python's negative wrap-around
                w = wrap[a, n] if periodic else 0
                if d == 2:
                    f0, f1 = frac[a, 0, n], frac[a, 1, n]
                    e0, e1 = one - f0, one - f1
                    val = (e0 * (e1 * v[q + offsets[w, 0]] + f1 * v[q + offsets[w, 1]])
                           + f0 * (e1 * v[q + offsets[w, 2]] + f1 * v[q + offsets[w, 3]]))
                elif d == 3:
                    f0, f1, f2 = frac[a, 0, n], frac[a, 1, n], frac[a, 2, n]
                    e0, e1, e2 = one - f0, one - f1, one - f2
                    val = (e0 * (e1 * (e2 * v[q + offsets[w, 0]] + f2 * v[q + offsets[w, 1]])
                                 + f1 * (e2 * v[q + offsets[w, 2]] + f2 * v[q + offsets[w, 3]]))
                           + f0 * (e1 * (e2 * v[q + offsets[w, 4]] + f2 * v[q + offsets[w, 5]])
                                   + f1 * (e2 * v[q + offsets[w, 6]] + f2 * v[q + offsets[w, 7]])))
                else:
                    val = 0.0 * one
                    for c in range(offsets.shape[1]):
                        wt = one
                        for k in range(d):
                            f = frac[a, k, n]
                            wt *= f if (c >> (d - 1 - k)) & 1 else one - f
                        val += wt * v[q + offsets[w, c]]
            else:
                val = frac[a, 0, n]
            bb = best[m]
            best[m] = val if val > bb else bb
    row = v[first:stop].copy() if in_place else v[first:stop]
    diff = np.empty(L, v.dtype)
    return _finish(row, out[first:stop], best, g[first:stop], inf, gamma, gam, omg, diff, diff.view(bits.dtype))


@njit(parallel=True, cache=True)
def _gather_jacobi(v, out, block, base, frac, wrap, g, offsets, gamma, gam, omg, one, bits, inf):
    N = v.shape[0]
    nb = (N + block - 1) // block
    chg = np.zeros(nb)
    sm = np.ones(nb, np.bool_)
    for b in prange(nb):
        chg[b], sm[b] = _gather_block(b * block, min(N, (b + 1) * block), v, out, base, frac, wrap, g, offsets,
                                      gamma, gam, omg, one, bits, inf, False)
    return chg.max(), sm.all()


@njit(parallel=True, cache=True)
def _gather_gauss_seidel(v, stripes, row, forward, base, frac, wrap, g, offsets, gamma, gam, omg, one, bits, inf):
    """In place, one first-axis slice (``row`` nodes) at a time; stripes of slices coloured red / black."""
    S = stripes.shape[0]
    chg = np.zeros(S)
    sm = np.ones(S, np.bool_)
    for colour in range(2):
        for s2 in prange((S - colour + 1) // 2):
            s = 2 * s2 + colour
            first, stop = stripes[s, 0], stripes[s, 1]
            for k in range(stop - first):
                r = first + k if forward else stop - 1 - k
                c, ok = _gather_block(r * row, (r + 1) * row, v, v, base, frac, wrap, g, offsets, gamma, gam, omg,
                                      one, bits, inf, True)
                chg[s] = max(chg[s], c)
                sm[s] = sm[s] and ok
    return chg.max(), sm.all()


def _stripes(n_blocks: int, reach: int, threads: int) -> np.ndarray:
    """``[S, 2]`` (first, stop) block ranges, each at least ``reach`` blocks wide (one stripe if that leaves fewer
    than two), as many as fit up to two per thread and colour."""
    width = max(1, int(reach))
    count = min(n_blocks // width, 4 * max(1, threads))
    if count < 2:
        return np.array([[0, n_blocks]], np.int64)
    edges = np.linspace(0, n_blocks, count + 1).round().astype(np.int64)  # widths differ by at most one
    return np.stack([edges[:-1], edges[1:]], axis=1)


def _threads() -> int:
    import numba

    return int(numba.get_num_threads())


# ---------------------------------------------------------------------------------------------------------
# Operators


class CpuKernel(SweepKernel):
    """A sweep kernel whose tables are host arrays and whose sweep is compiled (numba), Jacobi or Gauss–Seidel."""

    gauss_seidel = True
    host_arrays = True

    def __init__(self, system, grid: Grid, gamma: float, dtype: str = "float32", steps: int = 1):
        super().__init__(system, grid, gamma, dtype, steps)
        self.dtype = np.dtype(dtype)
        self.box_exit, self.tables = self._build(system, grid, dtype)

    def _build(self, system, grid: Grid, dtype: str):
        """``(box_exit [N] bool, tables)``."""
        raise NotImplementedError

    def _jacobi(self, v, out):
        raise NotImplementedError

    def _gauss_seidel(self, v, forward: bool):
        raise NotImplementedError

    def to_internal(self, v):
        return np.array(v, dtype=self.dtype).reshape(-1)  # one copy, converted on the way

    def _scalars(self):
        """``(γ, γ, 1 − γ, 1)`` as the compiled loops take them (the last three in the values' dtype) and an empty
        integer array of the values' width (the type of the bit patterns the sup-norm is reduced over)."""
        t = self.dtype.type
        bits = np.empty(0, np.int32 if self.dtype.itemsize == 4 else np.int64)
        return self.gamma, t(self.gamma), t(1.0 - self.gamma), t(1.0), bits

    def to_natural(self, v):
        return np.asarray(v).reshape(-1)

    def apply(self, v, t=None):
        """``T v`` (a new array; ``t`` is accepted for the JAX kernels' signature and ignored)."""
        out = np.empty_like(np.asarray(v, dtype=self.dtype))
        with serial_below(out.size):
            self._jacobi(np.asarray(v, dtype=self.dtype), out)
        return out

    def make_step(self):
        def step(v):
            v = np.asarray(v, dtype=self.dtype)
            out = np.empty_like(v)
            with serial_below(v.size):  # a small grid's sweep is less work than waking a team of threads
                change, same = self._jacobi(v, out)
            return out, float(change), bool(same)

        return step

    def make_gauss_seidel_step(self):
        """A sweep in place (one value array): the array passed in is updated and returned (copied first only if
        it cannot be written); the direction alternates forward / backward."""
        count = {"k": 0}

        def step(v):
            count["k"] += 1
            v = np.asarray(v, dtype=self.dtype)
            if not (v.flags.writeable and v.flags.c_contiguous):
                v = v.copy()
            with serial_below(v.size):
                change, same = self._gauss_seidel(v, count["k"] % 2 == 1)
            return v, float(change), bool(same)

        return step


class CpuSeparableTables(NamedTuple):
    p_idx: np.ndarray  #: [A, 4, P] int64: (θ, θ̇)-plane stencil corners (flat plane index)
    p_w: np.ndarray  #: [A, 4, P]: their weights
    dv: np.ndarray  #: [A, P] float64: ẋ' − ẋ = τ·ẍ(θ, θ̇, a)
    plane_in: np.ndarray  #: [A, P] bool: (θ', θ̇') inside the box
    g_plane_next: np.ndarray  #: [A, P] float64: the (θ, θ̇) part of the successor's margin
    x_lo: np.ndarray  #: [nv·nx] int64 (x innermost): the x-cell of x' = x + τẋ
    x_f: np.ndarray  #: [nv·nx]: its fraction
    x_run: np.ndarray  #: [nv, 3] int64: (i0, i1, m): for i0 ≤ i < i1 the x-cell is i + m
    x_in: np.ndarray  #: [nv·nx] bool: x' inside the box
    x_live: np.ndarray  #: [nv·nx] bool: x' inside the box and not failed
    alt_x: np.ndarray  #: [nv·nx]: the successor rule's value where (θ', θ̇') is inside and alive
    g_x_next: np.ndarray  #: [nv·nx] float64: the x part of the successor's margin
    g_node_x: np.ndarray  #: [nv·nx]: the x part of the nodes' margin (in the values' dtype, like every kernel's g)
    g_node_p: np.ndarray  #: [P]: the (θ, θ̇) part
    v_axis: np.ndarray  #: [nv] float64: the ẋ nodes


#: bytes of per-chunk scratch of the chunked scans (successors, box diagnostics): fixed, whatever the grid
CHUNK_SCRATCH = (1 << 18) * (4 * 8 * 6 + 64 + 8 * 8)


class CpuSeparableOperator(CpuKernel):
    """CartPole's separable update, fused per (θ, θ̇) plane; values kept as ``[θ, θ̇, ẋ, x]`` (x innermost, so
    both shifts read contiguous rows)."""

    name = "cpu-separable"

    @classmethod
    def check_applicable(cls, system, grid):
        check_separable(system, grid)
        probe = np.random.default_rng(1).uniform(np.array(grid.low) - 1, np.array(grid.high) + 1, size=(512, 4))
        zx, zp = probe.copy(), probe.copy()
        zx[:, 1:] = 0.0
        zp[:, :2] = 0.0
        whole = np.asarray(system.margin(probe, xp=np))
        parts = np.minimum(np.asarray(system.margin(zx, xp=np)), np.asarray(system.margin(zp, xp=np)))
        if not np.array_equal(whole, parts):
            raise InputError(f"the margin of {system.name} is not min(g(x), g(θ, θ̇)); use kernel 'separable'",
                             param="kernel")

    @classmethod
    def estimate_bytes(cls, system, grid: Grid, dtype: str, transient: bool = True, steps: int = 1) -> int:
        """Two value arrays (Jacobi sweeps), one bool per node (box diagnostics) and tables over (x, ẋ) and the
        (θ, θ̇) plane; ``transient``: one more value array while the layout is permuted at the start and end, and
        the float64 verification's two arrays."""
        b = np.dtype(dtype).itemsize
        nx, nv, nt, nw = grid.shape
        A, P, M = system.n_actions, nt * nw, nx * nv
        tables = A * P * (4 * 8 + 4 * b + 8 + 1 + 8) + M * (8 + b + 2 + 8 * 3) + 8 * (P + nv)
        work = 4 * M * b * 8  # plane buffers of the threads
        per_node = 2 * b + 1 + ((b + 2 * 8) if transient else 0)
        return int(grid.size * per_node + tables + work + (CHUNK_SCRATCH if transient else 0))

    def _build(self, system, grid, dtype):
        nx, nv, nt, nw = grid.shape
        P = nt * nw
        ax = grid.axes
        plane, p_idx, p_w, nexts = plane_stencil(system, grid, dtype)
        low, high = np.asarray(grid.low), np.asarray(grid.high)
        dv, pin, gpn = [], [], []
        for nxt in nexts:
            dv.append(nxt[:, 1])  # at ẋ = 0 this is exactly τ·ẍ, and ẋ + τ·ẍ is what the step computes
            pin.append(np.all((nxt[:, 2:] >= low[2:]) & (nxt[:, 2:] <= high[2:]), axis=1))
            nz = nxt.copy()
            nz[:, :2] = 0.0
            gpn.append(np.asarray(system.margin(nz, xp=np), dtype=np.float64))
        V, X = np.meshgrid(ax[1], ax[0], indexing="ij")  # [nv, nx]: x innermost
        xv = np.stack([X, V, np.zeros_like(X), np.zeros_like(X)], axis=-1).reshape(-1, 4)
        xn = np.asarray(system.step(xv, 0, xp=np), dtype=np.float64)[:, 0]  # x + τẋ, whatever the action
        x_lo, x_f, x_in = stencil(Grid(grid.low[:1], grid.high[:1], grid.shape[:1]), xn[:, None])
        x_lo = x_lo[:, 0].astype(np.int64)
        xz = np.zeros((nx * nv, 4))
        xz[:, 0] = xn
        g_xn = np.asarray(system.margin(xz, xp=np), dtype=np.float64)
        nodes_x = np.zeros((nx * nv, 4))
        nodes_x[:, 0] = X.reshape(-1)
        g_node_x = np.asarray(system.margin(nodes_x, xp=np), dtype=np.float64)
        g_node_p = np.asarray(system.margin(plane, xp=np), dtype=np.float64)
        # the successor rule's value for a successor that leaves the box alive: −max |g| over the nodes
        self.exit_value = -float(max(min(g_node_x.max(), g_node_p.max()), -min(g_node_x.min(), g_node_p.min())))
        x_live = x_in & (g_xn >= 0)
        t = CpuSeparableTables(
            p_idx.astype(np.int64), np.ascontiguousarray(p_w.astype(dtype)), np.stack(dv), np.stack(pin),
            np.stack(gpn), x_lo, x_f[:, 0].astype(dtype), _runs(x_lo.reshape(nv, nx)), x_in, x_live,
            np.where(g_xn < 0, g_xn, self.exit_value).astype(dtype), g_xn, g_node_x.astype(dtype),
            g_node_p.astype(dtype), np.asarray(ax[1], np.float64))
        self._v = (float(low[1]), float(high[1]), float(grid.spacing[1]))
        box_exit = np.zeros(grid.size, bool)
        _sep_box_exit(box_exit, P, t.dv, t.plane_in, t.g_plane_next, t.x_in, t.g_x_next, t.v_axis, *self._v[:2])
        reach = int(np.abs(t.p_idx // nw - (np.arange(P) // nw)[None, None, :]).max()) + 1
        self._stripes = _stripes(nt, reach, _threads()) * nw  # in planes
        return box_exit, t

    def margin_bound(self) -> float:
        return -self.exit_value

    def _args(self):
        t = self.tables
        return (t.p_idx, t.p_w, t.dv, t.plane_in, t.g_plane_next, t.x_lo, t.x_f, t.x_run, t.x_live, t.alt_x, t.g_x_next,
                t.g_node_x, t.g_node_p, t.v_axis, *self._v, self.exit_value, *self._scalars())

    def _shape(self, v):
        nx, nv, nt, nw = self.grid.shape
        return v.reshape(nt * nw, nx * nv)

    def _jacobi(self, v, out):
        return _sep_jacobi(self._shape(v), self._shape(out), *self._args())

    def _gauss_seidel(self, v, forward):
        return _sep_gauss_seidel(self._shape(v), self._stripes, forward, *self._args())

    def initial(self):
        t = self.tables
        return np.minimum(t.g_node_p[:, None], t.g_node_x[None, :]).astype(self.dtype).reshape(-1)

    def to_internal(self, v):
        nx, nv, nt, nw = self.grid.shape
        v = np.asarray(v).reshape(nx, nv, nt, nw).transpose(2, 3, 1, 0)
        return np.ascontiguousarray(v, dtype=self.dtype).reshape(-1)  # one copy, converted on the way

    def to_natural(self, v):
        nx, nv, nt, nw = self.grid.shape
        return np.ascontiguousarray(np.asarray(v).reshape(nt, nw, nv, nx).transpose(3, 2, 0, 1)).reshape(-1)


def _runs(lo: np.ndarray) -> np.ndarray:
    """``[rows, 3]``: per row of cell indices ``lo[j, i]``, the longest run ``i0 ≤ i < i1`` with ``lo = i + m``
    (``(n, n, 0)`` if none), so the compiled loop reads it as one contiguous shifted slice."""
    rows, n = lo.shape
    out = np.empty((rows, 3), np.int64)
    for j in range(rows):
        d = lo[j] - np.arange(n)
        best = (n, n, 0)
        i = 0
        while i < n:
            e = i
            while e < n and d[e] == d[i]:
                e += 1
            if e - i > best[1] - best[0]:
                best = (i, e, int(d[i]))
            i = e
        out[j] = best
    return out


class CpuGatherTables(NamedTuple):
    g: np.ndarray  #: [N]
    base: np.ndarray  #: [A, N] int32: flat lower corner of the successor's cell; −1: not interpolated
    frac: np.ndarray  #: [A, d, N]: the successor's position in its cell; where base is −1, frac[a, 0] holds the
    #: successor rule's value (failed margin or exit value): 4 + d·b bytes per node and action in all


class CpuGatherOperator(CpuKernel):
    """The general fused gather, compiled: per block of nodes, every action's ``2^d`` corners and the successor
    rule with a running max in cache, then the backup. Gauss–Seidel blocks are first-axis slices."""

    name = "cpu-gather"
    BLOCK = 2048  #: nodes per block of a Jacobi sweep

    @classmethod
    def estimate_bytes(cls, system, grid: Grid, dtype: str, transient: bool = True, steps: int = 1) -> int:
        """Tables of ``4 + d·b`` bytes per node and action, g, box_exit and two value arrays. ``transient``: the
        larger of the two phases of a solve — building (the successor scan's ``[A, N]`` rule tables beside the
        tables) and the float64 verification (a second, float64 operator and two float64 value arrays, beside the
        result and the first operator's box_exit) — plus the chunked scans' scratch."""
        A, N, d = system.n_actions, grid.size, grid.ndim
        b = np.dtype(dtype).itemsize

        wrap = 1 if grid.any_periodic else 0  # a wrap code per node and action on periodic grids

        def phase(bb):  # one operator of value width bb, its build transient and its two value arrays
            return A * (4 + d * bb + wrap) + bb + 1 + 2 * bb + A * (1 + bb)

        if not transient:
            return int(N * (A * (4 + d * b + wrap) + b + 1 + 2 * b))
        verify = phase(8) + b + 1 if b < 8 else 0
        return int(N * max(phase(b), verify) + CHUNK_SCRATCH)

    def _build(self, system, grid, dtype):
        A, N = system.n_actions, grid.size
        succ, base, frac_t, wrap = gather_tables(system, grid, dtype)
        self._offsets = corner_offsets(grid).astype(np.uint64)  # negative offsets wrap modulo 2^64
        self._wrap = wrap if wrap is not None else np.zeros((A, 0), np.uint8)
        self._row = row = N // grid.shape[0]
        rows = np.arange(N) // row
        reach = 1
        for a in range(A):  # how far along the first axis a successor's cell reaches (interpolated ones only)
            live = succ.interp[a]
            if live.any():
                r0 = base[a][live] // row - rows[live]
                reach = max(reach, int(np.abs(r0).max()), int(np.abs(r0 + 1).max()))
        # a periodic first axis joins the last slice to the first: no two stripes may then run side by side
        self._stripes = _stripes(grid.shape[0], grid.shape[0] if grid.periodic[0] else reach, _threads())
        for a in range(A):
            dead = ~succ.interp[a]
            base[a, dead] = -1
            frac_t[a, 0, dead] = succ.fixed[a, dead]
        t = CpuGatherTables(succ.g.astype(dtype), base, frac_t)
        return succ.box_exit, t

    def _args(self):
        t = self.tables
        # inf in the values' dtype: the node's own margin is the only one (min(g, inf) = g, no promotion)
        return (t.base, t.frac, self._wrap, t.g, self._offsets, *self._scalars(), self.dtype.type(np.inf))

    def _jacobi(self, v, out):
        return _gather_jacobi(v, out, self.BLOCK, *self._args())

    def _gauss_seidel(self, v, forward):
        return _gather_gauss_seidel(v, self._stripes, self._row, forward, *self._args())

    def initial(self):
        return self.tables.g.copy()

    def margin_bound(self) -> float:
        return float(np.abs(self.tables.g).max())


__all__ = ["CpuGatherOperator", "CpuKernel", "CpuSeparableOperator"]
