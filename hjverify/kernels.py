"""Sweep kernels: the same grid operator T_γ, computed three ways.

* ``gather`` — the straightforward reference: per node and action, the ``2^d`` cell corners are gathered and
  weighted by products of per-axis fractions recomputed every sweep.
* ``fused`` — the general fast path for systems without special structure (the kart): the gather's tables, with
  the successor rule and the max over actions folded into one pass per action.
* ``weights`` — the ``2^d`` corner indices and weights computed once (a sweep is ``2^d`` gathers and
  multiply-adds per node and action); correct, but slower than the gather on CPU (2^d times more table memory).
* ``separable`` — CartPole's structure (REFERENCE §2): ``x' = x + τẋ`` is a uniform shift along x that depends
  on ẋ only; ``ẋ' = ẋ + τẍ(θ, θ̇, a)`` is a uniform shift along ẋ that depends on (θ, θ̇) only; (θ', θ̇')
  depend on (θ, θ̇) only. The tensor-product interpolation then factors into a 4-point stencil on the
  (θ, θ̇) plane (shared by every (x, ẋ)), and two 2-point shifts along ẋ and x: 8 reads per node instead of 16
  gathers, on contiguous data. The structure is verified numerically against ``system.step`` when the kernel
  is built; a system that does not have it is refused.

All kernels apply SUCCESSOR_RULE identically (fixed values where the successor leaves the box) and agree with
the reference to float rounding (tests). Tables are built in chunks of nodes, in float64, so peak host memory
stays near the size of the tables themselves; :func:`estimate_bytes` predicts it before anything is allocated.
"""

from __future__ import annotations

import itertools

import numpy as np

from .bellman import safety_backup
from .grid import Grid
from .interpolation import stencil

CHUNK = 1 << 18  # nodes per chunk when building tables


def _chunk_states(grid: Grid, start: int, stop: int) -> np.ndarray:
    idx = np.unravel_index(np.arange(start, stop), grid.shape)
    lo, h = np.asarray(grid.low), grid.spacing
    return np.stack([lo[k] + idx[k] * h[k] for k in range(grid.ndim)], axis=-1)


def _strides(shape) -> np.ndarray:
    return np.array([int(np.prod(shape[k + 1 :])) for k in range(len(shape))], dtype=np.int64)


def node_margin(system, grid: Grid) -> np.ndarray:
    out = np.empty(grid.size)
    for s in range(0, grid.size, CHUNK):
        e = min(grid.size, s + CHUNK)
        out[s:e] = system.margin(_chunk_states(grid, s, e), xp=np)
    return out


def build_tables(system, grid: Grid, dtype: str, kind: str) -> dict:
    """Per-action successor tables for ``kind`` ("gather", "fused", "weights" or "separable"), as numpy arrays."""
    if kind == "fused":
        kind = "gather"
    A, N, d = system.n_actions, grid.size, grid.ndim
    g = node_margin(system, grid)
    exit_value = -float(np.max(np.abs(g)))
    strides = _strides(grid.shape)
    corners = list(itertools.product((0, 1), repeat=d))
    offsets = np.array([int(np.dot(c, strides)) for c in corners])
    t = {
        "interp": np.empty((A, N), bool),
        "fixed": np.empty((A, N), dtype),
        "box_exit": np.zeros(N, bool),
        "g": g.astype(dtype),
    }
    if kind == "gather":
        t["base"] = np.empty((A, N), np.int32)
        t["frac"] = np.empty((A, d, N), dtype)
    elif kind == "weights":
        t["idx"] = np.empty((A, len(corners), N), np.int32)
        t["w"] = np.empty((A, len(corners), N), dtype)
    for s in range(0, N, CHUNK):
        e = min(N, s + CHUNK)
        st = _chunk_states(grid, s, e)
        for a in range(A):
            nxt = np.asarray(system.step(st, a, xp=np), dtype=np.float64)
            lower, frac, inside = stencil(grid, nxt)
            gn = np.asarray(system.margin(nxt, xp=np))
            t["interp"][a, s:e] = inside
            t["fixed"][a, s:e] = np.where(gn < 0, gn, exit_value)
            t["box_exit"][s:e] |= ~inside & (gn >= 0)
            base = np.clip((lower * strides).sum(-1), 0, N - 1 - offsets.max())
            if kind == "gather":
                t["base"][a, s:e] = base
                t["frac"][a, :, s:e] = frac.T
            elif kind == "weights":
                for ci, c in enumerate(corners):
                    w = np.ones(e - s)
                    for k, bit in enumerate(c):
                        w = w * (frac[:, k] if bit else 1.0 - frac[:, k])
                    t["idx"][a, ci, s:e] = base + offsets[ci]
                    t["w"][a, ci, s:e] = w
    t["exit_value"] = exit_value
    if kind == "separable":
        t.update(_separable_tables(system, grid, dtype))
    return t


def estimate_bytes(system, grid: Grid, dtype: str, kind: str, transient: bool = True) -> int:
    """Bytes the tables and the iteration need (device arrays, plus the build's transient host memory)."""
    A, N, d = system.n_actions, grid.size, grid.ndim
    b = np.dtype(dtype).itemsize
    per_node = A * (1 + b) + b + 1 + 4 * b  # interp, fixed, g, box_exit, v / v_new / residual work
    if kind in ("gather", "fused"):
        per_node += A * (4 + d * b)
    elif kind == "weights":
        per_node += A * (2**d) * (4 + b)
    elif kind == "separable":
        per_node += 3 * A * b  # intermediates of one action
    extra = CHUNK * (d * 8 * 6 + 64) if transient else 0
    return int(N * per_node + extra)


# ---------------------------------------------------------------------------------------------------------
# CartPole's separable structure


def _separable_tables(system, grid: Grid, dtype: str) -> dict:
    if grid.ndim != 4:
        raise ValueError("the separable kernel needs a 4-D CartPole-like system")
    nx, nv, nt, nw = grid.shape
    ax = grid.axes
    h = grid.spacing
    A = system.n_actions
    # (θ, θ̇) plane successors and the ẋ increment, from the system's own step at x = ẋ = 0
    T, W = np.meshgrid(ax[2], ax[3], indexing="ij")
    plane = np.stack([np.zeros_like(T), np.zeros_like(T), T, W], axis=-1).reshape(-1, 4)
    out = {"p_idx": [], "p_w": [], "v_lo": [], "v_f": []}
    rng = np.random.default_rng(0)
    probe = rng.uniform(np.array(grid.low), np.array(grid.high), size=(512, 4))
    for a in range(A):
        nxt = np.asarray(system.step(plane, a, xp=np))
        # structure check: step(s) == (x + τẋ, ẋ + Δẋ(θ,θ̇), θ'(θ,θ̇), θ̇'(θ,θ̇))
        full = np.asarray(system.step(probe, a, xp=np))
        pz = probe.copy()
        pz[:, :2] = 0.0
        part = np.asarray(system.step(pz, a, xp=np))
        tau_x = (np.asarray(system.step(np.array([[0.0, 1.0, 0.0, 0.0]]), a)) - np.asarray(
            system.step(np.array([[0.0, 0.0, 0.0, 0.0]]), a)))[0, 0]
        pred = np.stack([probe[:, 0] + tau_x * probe[:, 1], probe[:, 1] + part[:, 1], part[:, 2], part[:, 3]], -1)
        if not np.allclose(full, pred, rtol=0, atol=1e-9):
            raise ValueError(f"{system.name} does not have the separable CartPole structure; use kernel 'weights'")
        # θ-θ̇ stencil (2-D), 4 corners
        sub = Grid(grid.low[2:], grid.high[2:], grid.shape[2:])
        lower, frac, _ = stencil(sub, nxt[:, 2:])
        base = lower[:, 0] * nw + lower[:, 1]
        idx, w = [], []
        for c0, c1 in itertools.product((0, 1), repeat=2):
            idx.append(base + c0 * nw + c1)
            w.append((frac[:, 0] if c0 else 1 - frac[:, 0]) * (frac[:, 1] if c1 else 1 - frac[:, 1]))
        out["p_idx"].append(np.stack(idx).astype(np.int32))
        out["p_w"].append(np.stack(w).astype(dtype))
        # ẋ shift by Δẋ(θ,θ̇)/dẋ cells, per plane point, for every ẋ node
        dv = nxt[:, 1] / h[1]  # [P]
        u = np.arange(nv)[:, None] + dv[None, :]  # [nv, P] continuous ẋ index of the successor
        lo = np.clip(np.floor(u), 0, nv - 2)
        out["v_lo"].append(lo.astype(np.int64))
        out["v_f"].append(np.clip(u - lo, 0, 1))
        out.setdefault("tau_x", tau_x)
    # x shift by τẋ/dx cells, per ẋ node, for every x node (same for every action)
    dx = out["tau_x"] * ax[1] / h[0]  # [nv]
    u = np.arange(nx)[:, None] + dx[None, :]  # [nx, nv]
    xlo = np.clip(np.floor(u), 0, nx - 2).astype(np.int64)
    xf = np.clip(u - xlo, 0, 1)
    # A 2-point interpolation at index lo(l) + {0, 1} with weights (1-f, f) is written as a sum of static
    # shifts: out[l] = sum_m c_m[l] * in[l + m], with c_m = (1-f)[lo-l == m] + f[lo+1-l == m]. Static shifts
    # are dense, fusable streaming operations; general gathers are not (on CPU they cost ~6x a copy).
    v_lo, v_f = np.stack(out["v_lo"]), np.stack(out["v_f"])  # [A, nv, P]
    v_sh, v_c = _shift_coefficients(v_lo - np.arange(nv)[None, :, None], v_f)
    x_sh, x_c = _shift_coefficients(xlo - np.arange(nx)[:, None], xf)
    return {
        "p_idx": np.stack(out["p_idx"]),  # [A, 4, P]
        "p_w": np.stack(out["p_w"]),  # [A, 4, P]
        "v_shifts": v_sh,  # static ints
        "v_c": np.ascontiguousarray(v_c.transpose(0, 1, 3, 2)[:, :, :, None, :]).astype(dtype),  # [K, A, P, 1, nv]
        "x_shifts": x_sh,
        "x_c": x_c[:, None, :, :].astype(dtype),  # [Kx, 1, nx, nv]
    }


def _shift_coefficients(m_lo: np.ndarray, f: np.ndarray):
    shifts = list(range(int(m_lo.min()), int(m_lo.max()) + 2))
    coef = np.stack([(1 - f) * (m_lo == m) + f * (m_lo + 1 == m) for m in shifts])
    keep = [i for i in range(len(shifts)) if np.any(coef[i] != 0)]
    return tuple(shifts[i] for i in keep), coef[keep]


# ---------------------------------------------------------------------------------------------------------
# Operators (JAX)


class Operator:
    """T_γ on one grid as pure JAX functions of ``(tables, v)``; ``v`` is the flat value vector [N]."""

    kind = "?"
    DEVICE_KEYS: tuple[str, ...] = ()

    def __init__(self, system, grid: Grid, gamma: float, dtype: str = "float32", host_tables=None):
        import jax.numpy as jnp

        self.system, self.grid, self.gamma, self.dtype = system, grid, float(gamma), dtype
        t = host_tables if host_tables is not None else build_tables(system, grid, dtype, self.kind)
        self.host = t
        self.exit_value = t["exit_value"]
        self.box_exit = t["box_exit"]
        self.g_np = t["g"].astype(np.float64)
        self._tables = {k: jnp.asarray(t[k]) for k in ("interp", "fixed", "g", *self.DEVICE_KEYS)}

    @property
    def tables(self) -> dict:
        return self._tables

    # Layout: kernels may keep the values in a permuted ("internal") order while iterating.
    pad = 0  #: nodes appended so that the node axis divides evenly across devices

    def to_internal(self, v):
        import jax.numpy as jnp

        if self.pad:
            v = jnp.concatenate([v, jnp.zeros(self.pad, v.dtype)])
            return self._put(v, self._vec_sharding)
        return v

    def to_natural(self, v):
        return v[: self.grid.size] if self.pad else v

    def shard(self, n_devices: int):
        """Spread the per-node tables (the bulk of the memory) over ``n_devices`` JAX devices.

        The node axis is padded to a multiple of the device count (padded nodes have g = 0, a fixed successor
        value 0, and stay 0). XLA inserts the collectives the gathers need.
        """
        import jax
        import jax.numpy as jnp
        from jax.sharding import Mesh, NamedSharding
        from jax.sharding import PartitionSpec as P

        devs = jax.devices()[:n_devices]
        if len(devs) < n_devices:
            raise ValueError(f"asked to shard over {n_devices} devices but JAX sees {len(jax.devices())}")
        mesh = Mesh(np.array(devs), ("nodes",))
        N = self.grid.size
        self.pad = (-N) % n_devices
        self._vec_sharding = NamedSharding(mesh, P("nodes"))
        self._put = jax.device_put
        out = {}
        for k, a in self._tables.items():
            axis = a.ndim - 1  # the node axis is last in every table
            if self.pad:
                fill = 0
                widths = [(0, 0)] * a.ndim
                widths[axis] = (0, self.pad)
                a = jnp.pad(a, widths, constant_values=fill)
            spec = P(*([None] * axis), "nodes")
            out[k] = jax.device_put(a, NamedSharding(mesh, spec))
        self._tables = out
        self.devices = devs
        return self

    def make_step(self):
        """A function ``v -> (T v, ‖T v − v‖∞, sign pattern unchanged)`` in the internal layout (jitted)."""
        import jax
        import jax.numpy as jnp

        def step(t, v):
            vn = self.apply(v, t)
            return vn, jnp.max(jnp.abs(vn - v)), jnp.all((vn > 0) == (v > 0))

        f = jax.jit(step)
        return lambda v: f(self._tables, v)

    def _raw_next(self, v, t):
        raise NotImplementedError

    def next_values(self, v, tables=None):
        import jax.numpy as jnp

        t = tables if tables is not None else self._tables
        return jnp.where(t["interp"], self._raw_next(v, t), t["fixed"])

    def q_values(self, v, tables=None):
        t = tables if tables is not None else self._tables
        return safety_backup(t["g"][None, :], self.next_values(v, t), self.gamma)

    def apply(self, v, tables=None):
        t = tables if tables is not None else self._tables
        return safety_backup(t["g"], self.next_values(v, t).max(axis=0), self.gamma)


def _interp_gather(v, base, frac, strides):
    """Multilinear interpolation of flat ``v`` at cells ``base`` (flat lower corners) with fractions ``frac``
    ``[d, M]``: the 2^d corners gathered one by one, weighted by products of per-axis fractions."""
    import jax.numpy as jnp

    acc = None
    for c in itertools.product((0, 1), repeat=len(strides)):
        off = int(np.dot(c, strides))
        w = None
        for k, bit in enumerate(c):
            wk = frac[k] if bit else 1.0 - frac[k]
            w = wk if w is None else w * wk
        term = w * jnp.take(v, base + off, mode="clip")
        acc = term if acc is None else acc + term
    return acc


class GatherOperator(Operator):
    kind = "gather"
    DEVICE_KEYS = ("base", "frac")

    def _raw_next(self, v, t):
        import jax.numpy as jnp

        strides = _strides(self.grid.shape)
        return jnp.stack([_interp_gather(v, t["base"][a], t["frac"][a], strides) for a in range(t["base"].shape[0])])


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
        gamma = self.gamma
        strides = _strides(self.grid.shape)

        def block_update(t, v, b):
            start = b * size
            sl = lambda a, axis=-1: jax.lax.dynamic_slice_in_dim(a, start, size, axis=axis)  # noqa: E731
            base, frac = sl(t["base"]), sl(t["frac"])
            interp, fixed, g = sl(t["interp"]), sl(t["fixed"]), sl(t["g"])
            best = None
            for a in range(base.shape[0]):
                val = jnp.where(interp[a], _interp_gather(v, base[a], frac[a], strides), fixed[a])
                best = val if best is None else jnp.maximum(best, val)
            return jax.lax.dynamic_update_slice_in_dim(v, safety_backup(g, best, gamma), start, axis=0)

        @jax.jit
        def sweep(t, v, forward):
            def body(i, w):
                b = jnp.where(forward, i, n_blocks - 1 - i)
                return block_update(t, w, b)

            vn = jax.lax.fori_loop(0, n_blocks, body, v)
            return vn, jnp.max(jnp.abs(vn - v)), jnp.all((vn > 0) == (v > 0))

        state = {"k": 0}

        def step(v):
            state["k"] += 1
            return sweep(self._tables, v, state["k"] % 2 == 1)

        return step


class FusedGatherOperator(GatherOperator):
    """The general fast path: the gather's tables, but one pass per action that folds the successor rule and
    the max over actions into the interpolation (no ``[A, N]`` intermediate is materialised)."""

    kind = "fused"

    def make_step(self):
        import jax
        import jax.numpy as jnp

        strides = _strides(self.grid.shape)
        gamma = self.gamma

        def step(t, v):
            best = None
            for a in range(t["base"].shape[0]):
                acc = _interp_gather(v, t["base"][a], t["frac"][a], strides)
                val = jnp.where(t["interp"][a], acc, t["fixed"][a])
                best = val if best is None else jnp.maximum(best, val)
            vn = safety_backup(t["g"], best, gamma)
            return vn, jnp.max(jnp.abs(vn - v)), jnp.all((vn > 0) == (v > 0))

        f = jax.jit(step)
        return lambda v: f(self._tables, v)


class WeightsOperator(Operator):
    kind = "weights"
    DEVICE_KEYS = ("idx", "w")

    def _raw_next(self, v, t):
        import jax.numpy as jnp

        A, C, N = t["idx"].shape
        vals = jnp.take(v, t["idx"].reshape(-1), mode="clip").reshape(A, C, N)
        return jnp.sum(t["w"] * vals, axis=1)


class SeparableOperator(Operator):
    """CartPole's factorised stencil. Values are kept internally as ``[θ, θ̇, x, ẋ]`` so that the (θ, θ̇)
    stencil gathers whole contiguous ``(x, ẋ)`` planes; the three stages run as separate compiled calls, since
    fused into one computation XLA re-computes the plane gathers inside every shifted read (measured 20x
    slower)."""

    kind = "separable"
    DEVICE_KEYS = ("p_idx", "p_w", "v_c", "x_c")

    def __init__(self, system, grid, gamma, dtype="float32", host_tables=None):
        t = host_tables if host_tables is not None else build_tables(system, grid, dtype, self.kind)
        nx, nv, nt, nw = grid.shape
        for k in ("interp", "fixed"):
            t[k] = t[k].reshape(-1, nx, nv, nt, nw).transpose(0, 3, 4, 1, 2).reshape(t[k].shape[0], -1)
        t["g_natural"] = t["g"]
        t["g"] = t["g"].reshape(nx, nv, nt, nw).transpose(2, 3, 0, 1).reshape(-1)
        super().__init__(system, grid, gamma, dtype, t)
        self.g_np = t["g_natural"].astype(np.float64)
        self.v_shifts = t["v_shifts"]
        self.x_shifts = t["x_shifts"]

    def to_internal(self, v):
        nx, nv, nt, nw = self.grid.shape
        return v.reshape(nx, nv, nt, nw).transpose(2, 3, 0, 1).reshape(-1)

    def to_natural(self, v):
        nx, nv, nt, nw = self.grid.shape
        return v.reshape(nt, nw, nx, nv).transpose(2, 3, 0, 1).reshape(-1)

    # -- stages ----------------------------------------------------------------------------------------
    def _plane(self, t, v, a):
        nx, nv, nt, nw = self.grid.shape
        V = v.reshape(nt * nw, nx, nv)
        return sum(t["p_w"][a, c][:, None, None] * V[t["p_idx"][a, c]] for c in range(4))

    def _vshift(self, t, A, a):
        return sum(t["v_c"][i, a] * S for i, S in enumerate(_shifted(A, self.v_shifts, 2)))

    def _xshift(self, t, B):
        return sum(t["x_c"][i] * S for i, S in enumerate(_shifted(B, self.x_shifts, 1)))

    def _raw_next(self, v, t):
        import jax.numpy as jnp

        return jnp.stack(
            [self._xshift(t, self._vshift(t, self._plane(t, v, a), a)).reshape(-1) for a in range(t["p_idx"].shape[0])]
        )

    def make_step(self):
        import jax
        import jax.numpy as jnp

        plane = jax.jit(self._plane, static_argnums=2)
        vshift = jax.jit(self._vshift, static_argnums=2)
        gamma = self.gamma

        def _x_combine(t, B, best, a):
            val = jnp.where(t["interp"][a], self._xshift(t, B).reshape(-1), t["fixed"][a])
            return val if best is None else jnp.maximum(best, val)

        x_combine = jax.jit(_x_combine, static_argnums=3)

        @jax.jit
        def finish(t, v, best):
            vn = safety_backup(t["g"], best, gamma)
            return vn, jnp.max(jnp.abs(vn - v)), jnp.all((vn > 0) == (v > 0))

        def step(v):
            t = self._tables
            best = None
            for a in range(t["p_idx"].shape[0]):
                best = x_combine(t, vshift(t, plane(t, v, a), a), best, a)
            return finish(t, v, best)

        return step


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


KERNELS = {
    "gather": GatherOperator,
    "fused": FusedGatherOperator,
    "weights": WeightsOperator,
    "separable": SeparableOperator,
}


def default_kernel(system) -> str:
    # "weights" is correct but measured slower than "gather" on CPU (its tables are 2^d times larger)
    return "separable" if system.name == "cartpole" else "fused"


def make_operator(system, grid: Grid, gamma: float, dtype: str = "float32", kernel: str = "auto") -> Operator:
    kind = default_kernel(system) if kernel == "auto" else kernel
    if kind not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; choose auto, {', '.join(KERNELS)}")
    return KERNELS[kind](system, grid, gamma, dtype)
