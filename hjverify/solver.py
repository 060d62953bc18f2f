"""Grid value iteration for the discounted safety Bellman equation and the undiscounted viability kernel.

The operator (see :mod:`hjverify.bellman`)::

    (T_γ V)(s) = (1 − γ)·g(s) + γ·min{ g(s), max_a V(f(s, a)) }

with ``V(f(s, a))`` the multilinear interpolant of the grid values at the successor, and the box-exit rule
below for successors outside the grid. For γ < 1, T_γ is a monotone γ-contraction in the sup norm; iteration
starts from ``V_0 = g`` (so the iterates decrease monotonically to the fixed point) and stops when the
a-posteriori bound ``γ/(1 − γ)·‖V_k − V_{k−1}‖∞`` (an upper bound on ‖V_k − V*‖∞) is at most ``tol``.

For γ = 1 (``V = min{g, max_a V∘f}``, the undiscounted kernel) there is no contraction, and a small change
per sweep says nothing about the distance to the fixed point (a doomed state's value can fall slowly for many
sweeps). Iteration from ``g`` is monotone decreasing; it stops at an exact floating-point fixed point
(``V_k == V_{k−1}``, status ``"converged"``) or when the safe set ``{V > 0}`` has not changed for
``sign_patience`` consecutive sweeps *and* the change is at most ``tol`` (status ``"sign_stable"``, the practical
rule; the last change is reported). Both count as success.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .bellman import safety_backup
from .grid import Grid
from .interpolation import corners, interpolate, stencil
from .systems import System

#: The rule for successors the grid cannot interpolate, stored in every artifact.
SUCCESSOR_RULE = (
    "a successor s' inside the closed grid box is interpolated multilinearly (failed states inside the box keep "
    "evolving, so V is the min-over-time margin); outside the box it takes the fixed value g(s') if g(s') < 0 "
    "(a failure beyond the grid) and otherwise exit_value = -max_nodes |g| (leaving the box counts as failure). "
    "Fixed values do not depend on V, so monotonicity and contraction are kept"
)

@dataclass(frozen=True)
class SolverSettings:
    """How to iterate. ``SolverSettings.with_accuracy("high")`` gives a preset."""

    gamma: float = 0.99  #: discount in (0, 1]; 1 is the undiscounted kernel
    tol: float = 1e-4  #: γ<1: target a-posteriori error bound; γ=1: largest change accepted with a stable set
    max_iterations: int = 20_000  #: hard cap on sweeps, honoured exactly
    dtype: str = "float32"  #: "float32" or "float64"
    sign_patience: int = 200  #: γ=1: stop after this many sweeps without a change of the safe set
    chunk: int = 25  #: sweeps per compiled call (granularity of progress reports)
    horizon: int | None = None  #: γ=1 only: the H-step value, exactly H sweeps from g (status "horizon")

    _PRESETS = {"low": dict(tol=1e-3), "medium": dict(tol=1e-4), "high": dict(tol=1e-6, dtype="float64")}

    @classmethod
    def with_accuracy(cls, level: str, **overrides) -> SolverSettings:
        if level not in cls._PRESETS:
            raise ValueError(f"unknown accuracy {level!r}; choose one of {sorted(cls._PRESETS)}")
        return cls(**{**cls._PRESETS[level], **overrides})

    def __post_init__(self):
        if not (isinstance(self.gamma, (int, float)) and 0.0 < self.gamma <= 1.0):
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not (self.tol > 0 and math.isfinite(self.tol)):
            raise ValueError(f"tol must be a positive number, got {self.tol!r}")
        if int(self.max_iterations) < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if int(self.sign_patience) < 1 or int(self.chunk) < 1:
            raise ValueError("sign_patience and chunk must be >= 1")
        if self.horizon is not None and (int(self.horizon) < 1 or self.gamma != 1.0):
            raise ValueError(f"horizon {self.horizon!r}: needs gamma = 1 and a horizon >= 1")

    def describe(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------------
# Successor tables (computed once per solve, in float64)


@dataclass
class Successors:
    """Where every node goes under every action: interpolation stencils and the box-exit values."""

    lower: np.ndarray  #: int64 [A, N, d]
    frac: np.ndarray  #: float64 [A, N, d]
    interp: np.ndarray  #: bool [A, N], the successor's value is interpolated
    fixed_value: np.ndarray  #: float64 [A, N], the value used where ``interp`` is False (SUCCESSOR_RULE)
    box_exit: np.ndarray  #: bool [A, N], left the box although g(s') >= 0 (an artefact of the box)
    exit_value: float  #: the constant value of a box exit


def successors(system: System, grid: Grid) -> Successors:
    """Successor stencils of every node under every action, and the fixed values of SUCCESSOR_RULE."""
    states = grid.states(np.float64).reshape(-1, grid.ndim)
    g = np.asarray(system.margin(states, xp=np), dtype=np.float64)
    exit_value = -float(np.max(np.abs(g)))
    lo, fr, ip, fv, bx = [], [], [], [], []
    for a in range(system.n_actions):
        nxt = np.asarray(system.step(states, a, xp=np), dtype=np.float64)
        lower, frac, inside = stencil(grid, nxt)
        gn = np.asarray(system.margin(nxt, xp=np), dtype=np.float64)
        lo.append(lower)
        fr.append(frac)
        ip.append(inside)
        fv.append(np.where(gn < 0, gn, exit_value))
        bx.append(~inside & (gn >= 0))
    return Successors(np.stack(lo), np.stack(fr), np.stack(ip), np.stack(fv), np.stack(bx), exit_value)


# ---------------------------------------------------------------------------------------------------------
# The operator


def reference_next_values(values: np.ndarray, system: System, grid: Grid) -> np.ndarray:
    """``V(f(s, a))`` for all actions, shape [A, *grid.shape], by plain numpy (float64), from scratch.

    Recomputes the successors and applies SUCCESSOR_RULE without the precomputed tables: an independent
    implementation that the tests compare with the JAX kernels.
    """
    states = grid.states(np.float64)
    g = np.asarray(system.margin(states, xp=np))
    exit_value = -float(np.max(np.abs(g)))
    out = []
    for a in range(system.n_actions):
        nxt = np.asarray(system.step(states, a, xp=np), dtype=np.float64)
        v = interpolate(values.astype(np.float64), grid, nxt)
        gn = np.asarray(system.margin(nxt, xp=np))
        fixed = np.where(gn < 0, gn, exit_value)
        out.append(np.where(np.isnan(v), fixed, v))
    return np.stack(out)


def reference_backup(values: np.ndarray, system: System, grid: Grid, gamma: float) -> np.ndarray:
    """One application of T_γ in float64 numpy (the reference operator)."""
    g = np.asarray(system.margin(grid.states(np.float64), xp=np))
    nxt = reference_next_values(values, system, grid)
    return safety_backup(g, nxt.max(axis=0), gamma)


class GridOperator:
    """T_γ on one grid, as JAX functions of the flat value vector. Build once, apply many times."""

    def __init__(self, system: System, grid: Grid, gamma: float, dtype: str = "float32", succ=None):
        import jax.numpy as jnp

        self.system, self.grid, self.gamma, self.dtype = system, grid, float(gamma), dtype
        self.succ = succ if succ is not None else successors(system, grid)
        A, N, d = self.succ.lower.shape
        strides = np.array([int(np.prod(grid.shape[k + 1 :])) for k in range(d)], dtype=np.int64)
        if N >= 2**31:
            raise ValueError(f"grid of {N} nodes is too large for 32-bit indices")
        base = (self.succ.lower * strides).sum(-1)
        self._offsets = [int(np.dot(c, strides)) for c in corners(d)]
        self._corners = corners(d)
        # Clamp so that corner reads stay in range even where the point is outside (masked later).
        self._base = jnp.asarray(np.clip(base, 0, N - 1 - max(self._offsets)).astype(np.int32))
        self._frac = jnp.asarray(np.moveaxis(self.succ.frac, -1, 1).astype(dtype))  # [A, d, N]
        self._interp = jnp.asarray(self.succ.interp)
        self._fixed = jnp.asarray(self.succ.fixed_value.astype(dtype))
        states = grid.states(np.float64).reshape(-1, d)
        self.g_np = np.asarray(system.margin(states, xp=np), dtype=np.float64)
        self.g = jnp.asarray(self.g_np.astype(dtype))

    @property
    def tables(self):
        """The arrays the kernels read; passed to jitted code as arguments (never baked in as constants)."""
        return (self._base, self._frac, self._interp, self._fixed, self.g)

    def next_values(self, v, tables=None):
        """``V(f(s, a))`` for every action: [A, N] from the flat values ``v`` [N]."""
        import jax.numpy as jnp

        base_all, frac_all, interp, fixed, _ = tables if tables is not None else self.tables
        outs = []
        for a in range(base_all.shape[0]):
            base, frac = base_all[a], frac_all[a]
            acc = jnp.zeros_like(v)
            for c, off in zip(self._corners, self._offsets):
                w = None
                for k, bit in enumerate(c):
                    wk = frac[k] if bit else 1.0 - frac[k]
                    w = wk if w is None else w * wk
                acc = acc + w * jnp.take(v, base + off, mode="clip")
            outs.append(jnp.where(interp[a], acc, fixed[a]))
        return jnp.stack(outs)

    def q_values(self, v, tables=None):
        """Per-action Q_γ(s, a), shape [A, N]."""
        g = (tables if tables is not None else self.tables)[-1]
        return safety_backup(g[None, :], self.next_values(v, tables), self.gamma)

    def apply(self, v, tables=None):
        """``T_γ v`` for flat ``v`` [N]."""
        g = (tables if tables is not None else self.tables)[-1]
        return safety_backup(g, self.next_values(v, tables).max(axis=0), self.gamma)


# ---------------------------------------------------------------------------------------------------------
# Result


@dataclass
class Solution:
    """Result of :func:`solve`: the values, how they were obtained, and how far they can be from the truth."""

    system: System
    grid: Grid
    settings: SolverSettings
    values: np.ndarray  #: grid-shaped fixed-point estimate
    iterations: int
    residuals: np.ndarray  #: ‖V_k − V_{k−1}‖∞ for each sweep k = 1..iterations
    seconds: float
    success: bool
    status: str  #: "converged", "sign_stable" or "max_iterations"
    message: str
    box_exit_fraction: float = float("nan")  #: share of safe nodes with a successor leaving the box (g ≥ 0)
    box_face_fraction: float = float("nan")  #: share of safe nodes lying on a face of the box where g ≥ 0
    extra: dict = field(default_factory=dict)

    @property
    def gamma(self) -> float:
        return self.settings.gamma

    @property
    def converged(self) -> bool:
        return self.success

    @property
    def last_change(self) -> float:
        return float(self.residuals[-1]) if len(self.residuals) else float("inf")

    @property
    def error_bound(self) -> float:
        """A-posteriori bound γ/(1−γ)·‖V_k − V_{k−1}‖∞ on ‖V_k − V*‖∞ (inf for γ = 1 or no sweep)."""
        if self.gamma >= 1.0 or not len(self.residuals):
            return float("inf")
        return self.gamma / (1.0 - self.gamma) * self.last_change

    @property
    def margin(self) -> np.ndarray:
        states = self.grid.states(np.float64)
        return np.asarray(self.system.margin(states, xp=np))

    @property
    def safe(self) -> np.ndarray:
        return self.values > 0

    @property
    def safe_fraction(self) -> float:
        return float(np.mean(self.values > 0))

    def operator(self, dtype: str | None = None) -> GridOperator:
        return GridOperator(self.system, self.grid, self.gamma, dtype or str(self.values.dtype))

    def q_values(self) -> np.ndarray:
        """Per-action Q_γ(s, a) = backup of the stored values, shape [n_actions, *grid.shape]."""
        import jax.numpy as jnp

        with _x64_context(str(self.values.dtype)):
            op = self.operator()
            q = op.q_values(jnp.asarray(self.values.reshape(-1)))
            return np.asarray(q).reshape((-1, *self.grid.shape))

    def greedy_policy(self) -> np.ndarray:
        """Index of the safest action at each node (argmax_a Q), shape grid.shape."""
        return np.argmax(self.q_values(), axis=0)

    def value_at(self, states: np.ndarray) -> np.ndarray:
        """Interpolated value at arbitrary states [..., d] (NaN outside the grid box)."""
        return interpolate(self.values, self.grid, states)

    def summary(self) -> dict:
        return {
            "system": self.system.name,
            "gamma": self.gamma,
            "grid_shape": list(self.grid.shape),
            "iterations": self.iterations,
            "converged": bool(self.success),
            "status": self.status,
            "message": self.message,
            "last_change": self.last_change,
            "error_bound": self.error_bound,
            "safe_fraction": self.safe_fraction,
            "constraint_fraction": float(np.mean(self.margin >= 0)),
            "box_exit_fraction": self.box_exit_fraction,
            "box_face_fraction": self.box_face_fraction,
            "dtype": self.settings.dtype,
            "seconds": self.seconds,
        }


# ---------------------------------------------------------------------------------------------------------
# Iteration


def _make_chunk(op: GridOperator, settings: SolverSettings):
    """A jitted function running up to ``n`` sweeps, stopping early at the stopping rule."""
    import jax
    import jax.numpy as jnp

    gamma = settings.gamma
    discounted = gamma < 1.0
    thr = settings.tol * (1.0 - gamma) / gamma if discounted else settings.tol
    patience = int(settings.sign_patience)
    size = int(settings.chunk)

    def chunk(tables, v, stable, n):
        hist0 = jnp.full((size,), jnp.nan, dtype=v.dtype)

        def cond(c):
            v, k, stable, done, hist = c
            return (k < n) & (~done)

        def body(c):
            v, k, stable, done, hist = c
            v_new = op.apply(v, tables)
            res = jnp.max(jnp.abs(v_new - v))
            same = jnp.all((v_new > 0) == (v > 0))
            stable = jnp.where(same, stable + 1, 0)
            if discounted:
                done = res <= thr
            else:
                done = (res == 0) | ((stable >= patience) & (res <= thr))
            return v_new, k + 1, stable, done, hist.at[k].set(res)

        v, k, stable, done, hist = jax.lax.while_loop(
            cond, body, (v, jnp.int32(0), stable, jnp.bool_(False), hist0)
        )
        return v, k, stable, done, hist

    return jax.jit(chunk)


def _x64_context(dtype: str):
    import contextlib

    if dtype != "float64":
        return contextlib.nullcontext()
    import jax

    try:
        return jax.enable_x64(True)
    except AttributeError:  # older JAX
        from jax.experimental import enable_x64

        return enable_x64()


def solve(
    system: System,
    grid: Grid | None = None,
    settings: SolverSettings | None = None,
    *,
    initial: np.ndarray | None = None,
    progress: Callable[[int, float], None] | None = None,
    **overrides,
) -> Solution:
    """Value iteration of T_γ on ``grid`` (default: the system's) from ``initial`` (default: g).

    Keyword ``overrides`` replace fields of ``settings`` (``solve(sys, gamma=1.0)``). ``progress(k, change)``
    is called after each chunk of sweeps. Not converging within ``max_iterations`` is reported
    (``success=False``), not raised; only bad input raises ``ValueError``.
    """
    import jax.numpy as jnp

    settings = replace(settings or SolverSettings(), **overrides)
    grid = grid or Grid.for_system(system)
    if grid.ndim != system.state_dim:
        raise ValueError(f"grid has {grid.ndim} axes, {system.name} has {system.state_dim} states")
    t0 = time.perf_counter()
    with _x64_context(settings.dtype):
        dtype = np.dtype(settings.dtype)
        succ = successors(system, grid)
        op = GridOperator(system, grid, settings.gamma, settings.dtype, succ=succ)
        if initial is None:
            v = jnp.asarray(op.g_np.astype(dtype))
        else:
            initial = np.asarray(initial, dtype=dtype)
            if initial.shape != grid.shape:
                raise ValueError(f"initial values have shape {initial.shape}, grid has {grid.shape}")
            v = jnp.asarray(initial.reshape(-1))
        chunk = _make_chunk(op, settings)
        stable = jnp.int32(0)
        total, hist, done = 0, [], False
        max_it = int(settings.max_iterations)
        if settings.horizon is not None:
            max_it = min(max_it, int(settings.horizon))
        while total < max_it and not done:
            n = min(int(settings.chunk), max_it - total)
            v, k, stable, done_j, h = chunk(op.tables, v, stable, jnp.int32(n))
            k = int(k)
            hist.append(np.asarray(h[:k], dtype=np.float64))
            total += k
            done = bool(done_j)
            if progress is not None and k:
                progress(total, float(hist[-1][-1]))
        values = np.asarray(v).reshape(grid.shape)
    residuals = np.concatenate(hist) if hist else np.zeros(0)
    seconds = time.perf_counter() - t0

    status, success = "max_iterations", False
    last = float(residuals[-1]) if len(residuals) else float("inf")
    if not done and settings.horizon is not None and total == int(settings.horizon):
        status, success = "horizon", True
    if done:
        success = True
        discounted = settings.gamma < 1.0
        if discounted or last == 0.0:
            status = "converged"
        else:
            status = "sign_stable"
    if status == "converged" and settings.gamma < 1.0:
        message = f"error bound {settings.gamma / (1 - settings.gamma) * last:.3g} <= tol {settings.tol:g}"
    elif status == "converged":
        message = "exact fixed point (no value changed in the last sweep)"
    elif status == "sign_stable":
        message = (
            f"safe set unchanged for {settings.sign_patience} sweeps; last sup-norm change {last:.3g} "
            "(no error bound without discount)"
        )
    elif status == "horizon":
        message = (
            f"{total}-step value (finite horizon; the undiscounted iteration is cut there); "
            f"last sup-norm change {last:.3g}"
        )
    else:
        message = f"stopped at max_iterations={max_it}; last sup-norm change {last:.3g}"

    safe = values.reshape(-1) > 0
    n_safe = max(int(safe.sum()), 1)
    box_exit = succ.box_exit.any(axis=0)
    on_face = _box_face_mask(system, grid)
    sol = Solution(
        system=system,
        grid=grid,
        settings=settings,
        values=values,
        iterations=total,
        residuals=residuals,
        seconds=seconds,
        success=success,
        status=status,
        message=message,
        box_exit_fraction=float((safe & box_exit).sum() / n_safe),
        box_face_fraction=float((safe & on_face).sum() / n_safe),
    )
    return sol


def _box_face_mask(system: System, grid: Grid) -> np.ndarray:
    """Nodes on a face of the grid box, excluding faces where the margin is already negative or zero."""
    states = grid.states(np.float64)
    face = np.zeros(grid.shape, dtype=bool)
    for k in range(grid.ndim):
        idx = [slice(None)] * grid.ndim
        for end in (0, grid.shape[k] - 1):
            idx[k] = end
            face[tuple(idx)] = True
    g = np.asarray(system.margin(states, xp=np))
    # Faces that bound the constraint set itself (g <= 0 there) are not artefacts of the box.
    return (face & (g > 0)).reshape(-1)


def print_progress(k: int, change: float) -> None:
    """Default progress reporter: one overwritten line on stderr."""
    print(f"\rsweep {k:6d}  change {change:.3e}", end="", file=sys.stderr, flush=True)
