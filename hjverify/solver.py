"""Grid value iteration for the discounted safety Bellman equation and the undiscounted viability kernel.

The operator (see :mod:`hjverify.bellman`)::

    (T_γ V)(s) = (1 − γ)·g(s) + γ·min{ g(s), max_a V(f(s, a)) }

with ``V(f(s, a))`` the multilinear interpolant of the grid values at the successor, and
:data:`SUCCESSOR_RULE` for successors outside the grid. For γ < 1, T_γ is a monotone γ-contraction in the sup norm; iteration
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
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .bellman import safety_backup
from .grid import Grid
from .interpolation import interpolate
from .kernels import GatherOperator, estimate_bytes, make_operator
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
    chunk: int = 25  #: sweeps between progress reports
    horizon: int | None = None  #: γ=1 only: the H-step value, exactly H sweeps from g (status "horizon")
    kernel: str = "auto"  #: sweep kernel: "auto" (fastest for the system), "gather", "fused", "weights", "separable"
    memory_limit: int | None = None  #: bytes the solve may use (default: available memory of the device)
    devices: int = 1  #: shard the grid's tables across this many JAX devices (uses the gather kernel)
    ordering: str = "jacobi"  #: "jacobi" (all nodes at once) or "gauss-seidel" (in place, gather kernel)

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
        if self.kernel not in ("auto", "gather", "fused", "weights", "separable"):
            raise ValueError(f"kernel must be auto, gather, fused, weights or separable, got {self.kernel!r}")
        if self.ordering not in ("jacobi", "gauss-seidel"):
            raise ValueError(f"ordering must be 'jacobi' or 'gauss-seidel', got {self.ordering!r}")
        if int(self.devices) < 1:
            raise ValueError(f"devices must be >= 1, got {self.devices!r}")
        if int(self.sign_patience) < 1 or int(self.chunk) < 1:
            raise ValueError("sign_patience and chunk must be >= 1")
        if self.horizon is not None and (int(self.horizon) < 1 or self.gamma != 1.0):
            raise ValueError(f"horizon {self.horizon!r}: needs gamma = 1 and a horizon >= 1")

    def describe(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------------------
# Successor tables (computed once per solve, in float64)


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


#: The straightforward reference kernel (see :mod:`hjverify.kernels`).
GridOperator = GatherOperator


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
        """The reference (gather) operator of this solution's problem."""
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
    from .kernels import default_kernel

    kind = settings.kernel if settings.kernel != "auto" else default_kernel(system)
    if settings.devices > 1 or settings.ordering == "gauss-seidel":
        kind = "gather"
    need = estimate_bytes(system, grid, settings.dtype, kind)
    avail = settings.memory_limit or available_memory() * max(1, settings.devices)
    if need > avail:
        raise MemoryError(
            f"grid {'x'.join(map(str, grid.shape))} needs about {need / 2**30:.1f} GiB with kernel {kind!r} but "
            f"{avail / 2**30:.1f} GiB is available; use fewer nodes, float32, or shard across devices"
        )
    with _x64_context(settings.dtype):
        dtype = np.dtype(settings.dtype)
        op = make_operator(system, grid, settings.gamma, settings.dtype, kind)
        if settings.devices > 1:
            op.shard(settings.devices)
        if initial is None:
            v = op.tables["g"]  # V_0 = g, already in the kernel's internal (padded, sharded) layout
        else:
            initial = np.asarray(initial, dtype=dtype)
            if initial.shape != grid.shape:
                raise ValueError(f"initial values have shape {initial.shape}, grid has {grid.shape}")
            v = op.to_internal(jnp.asarray(initial.reshape(-1)))
        step = op.make_gauss_seidel_step() if settings.ordering == "gauss-seidel" else op.make_step()
        gamma = settings.gamma
        thr = settings.tol * (1.0 - gamma) / gamma if gamma < 1.0 else settings.tol
        max_it = int(settings.max_iterations)
        if settings.horizon is not None:
            max_it = min(max_it, int(settings.horizon))
        hist: list[float] = []
        stable, done, total = 0, False, 0
        while total < max_it and not done:
            v, res, same = step(v)
            res = float(res)
            hist.append(res)
            total += 1
            stable = stable + 1 if bool(same) else 0
            if gamma < 1.0:
                done = res <= thr
            else:
                done = res == 0.0 or (stable >= settings.sign_patience and res <= thr)
            if progress is not None and (total % settings.chunk == 0 or done):
                progress(total, res)
        values = np.asarray(op.to_natural(v)).reshape(grid.shape)
    residuals = np.asarray(hist, dtype=np.float64)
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
        rounding = float(np.finfo(np.float32).eps) * float(np.max(np.abs(values)))
        if settings.dtype == "float32" and gamma < 1.0 and thr < 4 * rounding:
            message += (
                f" (the change needed, {thr:.2g}, is near float32 rounding of the values, {rounding:.2g}; "
                "use --dtype float64 for this tolerance)"
            )

    safe = values.reshape(-1) > 0
    n_safe = max(int(safe.sum()), 1)
    box_exit = op.box_exit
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


def available_memory() -> int:
    """Bytes free for a solve: the default JAX device's limit on accelerators, MemAvailable on the host."""
    import jax

    dev = jax.devices()[0]
    if dev.platform != "cpu":
        try:
            stats = dev.memory_stats() or {}
            if "bytes_limit" in stats:
                return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
        except Exception:  # memory_stats is not available on every backend
            pass
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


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
