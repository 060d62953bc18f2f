"""Grid value iteration for the discounted safety Bellman equation and the undiscounted viability kernel.

The operator (see :mod:`hjverify.bellman`)::

    (T_γ V)(s) = (1 − γ)·g(s) + γ·min{ g(s), max_a V(f(s, a)) }

with ``V(f(s, a))`` the multilinear interpolant of the grid values at the successor, and
:data:`SUCCESSOR_RULE` for successors outside the grid. For γ < 1, T_γ is a monotone γ-contraction in the sup
norm; iteration starts from ``V_0 = g`` (so the iterates decrease monotonically to the fixed point) and stops
when the a-posteriori bound ``γ/(1 − γ)·‖V_k − V_{k−1}‖∞`` (an upper bound on ‖V_k − V*‖∞) is at most ``tol``.

For γ = 1 (``V = min{g, max_a V∘f}``, the undiscounted kernel) there is no contraction, and a small change
per sweep says nothing about the distance to the fixed point (a doomed state's value can fall slowly for many
sweeps). Iteration from ``g`` is monotone decreasing; it stops at an exact floating-point fixed point
(``V_k == V_{k−1}``, status ``"converged"``) or when the safe set ``{V > 0}`` has not changed for
``sign_patience`` consecutive sweeps *and* the change is at most ``tol`` (status ``"sign_stable"``, the practical
rule; the last change is reported). Both count as success.

The path of one solve: :func:`solve` checks the problem, :func:`choose_kernel` picks the kernel (refusing an
explicit choice the settings cannot use), :func:`check_memory` refuses a grid that cannot fit, ``_iterate`` runs
the sweeps, :func:`_outcome` decides status and message, :func:`box_diagnostics` measures how much the grid box
matters, and the result is a :class:`Solution`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import InputError, ResourceError
from ..options import setting as _setting
from ..safeio import check_interrupt, host_memory
from ..systems import System
from .bellman import safety_backup
from .grid import Grid
from .interpolation import interpolate
from .kernels import (
    CHUNK,
    SweepKernel,
    auto_kernel,
    chunk_states,
    get_kernel,
    kernel_names,
    make_operator,
    node_margin,
    x64_context,
)

#: The rule for successors the grid cannot interpolate, stored in every artifact.
SUCCESSOR_RULE = (
    "failure is terminal: a successor s' with g(s') < 0 takes the fixed value g(s') (as the environment ends the "
    "episode there, and as the learner's target does); a successor that has not failed is interpolated "
    "multilinearly if it lies in the closed grid box and otherwise takes exit_value = -max_nodes |g| (leaving the "
    "box counts as failure). Fixed values do not depend on V, so monotonicity and contraction are kept"
)


@dataclass(frozen=True)
class SolverSettings:
    """How to iterate. The fields' metadata carries the help text the command line shows."""

    gamma: float = _setting(0.99, "discount in (0, 1]; 1 = the undiscounted kernel")
    tol: float = _setting(1e-4, "target error bound (gamma < 1) / largest accepted change with a stable set (gamma = 1)")
    max_iterations: int = _setting(20_000, "hard cap on sweeps (honoured exactly)")
    dtype: str = _setting("float32", "floating-point type of the sweeps", choices=("float32", "float64"))
    sign_patience: int = _setting(200, "gamma = 1: stop after this many sweeps without a change of the safe set")
    chunk: int = _setting(25, "sweeps between progress reports")
    horizon: int | None = _setting(None, "gamma = 1 only: the H-step min-over-time value (exactly H sweeps from g)")
    kernel: str = _setting("auto", "sweep kernel (auto: the system's preferred one; on a CPU its compiled "
                           "multi-core twin, cpu-separable or cpu-gather)",
                           choices=lambda: ("auto", *kernel_names()))
    memory_limit: int | None = _setting(None, "bytes the solve may use (default: the device's available memory)")
    devices: int = _setting(1, "shard the grid's tables across this many JAX devices")
    ordering: str = _setting("jacobi", "sweep ordering (gauss-seidel: in place, block by block along the outer "
                             "axis — the first, or θ for cpu-separable — same fixed point and bound, often fewer "
                             "sweeps)", choices=("jacobi", "gauss-seidel"))
    steps: int = _setting(1, "back up this many steps over all action sequences before interpolating (kernel "
                          "multistep; fewer interpolations, less numerical diffusion)")

    def __post_init__(self):
        def bad(name, why):
            raise InputError(f"{name} {why}, got {getattr(self, name)!r}", param=name)

        if not (isinstance(self.gamma, (int, float)) and 0.0 < self.gamma <= 1.0):
            bad("gamma", "must be in (0, 1]")
        if not (isinstance(self.tol, (int, float)) and np.isfinite(self.tol) and self.tol > 0):
            bad("tol", "must be a positive number")
        if int(self.max_iterations) < 0:
            bad("max_iterations", "must be >= 0")
        for name in ("dtype", "kernel", "ordering"):
            if getattr(self, name) not in _choices(name):
                bad(name, f"must be one of {', '.join(_choices(name))}")
        if int(self.devices) < 1:
            bad("devices", "must be >= 1")
        if int(self.sign_patience) < 1:
            bad("sign_patience", "must be >= 1")
        if int(self.chunk) < 1:
            bad("chunk", "must be >= 1")
        if self.horizon is not None and (int(self.horizon) < 1 or self.gamma != 1.0):
            raise InputError(f"horizon {self.horizon!r}: needs gamma = 1 and a horizon >= 1", param="horizon")
        if not (isinstance(self.steps, int) and 1 <= self.steps <= 12):
            bad("steps", "must be an integer in [1, 12]")
        if self.horizon is not None and int(self.horizon) % self.steps:
            raise InputError(f"horizon {self.horizon} is not a multiple of steps {self.steps}", param="horizon")
        if self.horizon is not None and self.ordering != "jacobi":
            raise InputError("horizon needs ordering 'jacobi': a Gauss–Seidel sweep is not one application of T, "
                             "so H sweeps would not give the H-step value", param="ordering")

    def describe(self) -> dict:
        return asdict(self)

    @property
    def contraction(self) -> float:
        """The contraction factor of one sweep: γ^steps."""
        return self.gamma**self.steps


def _choices(name: str) -> tuple:
    (f,) = [f for f in fields(SolverSettings) if f.name == name]
    c = f.metadata["choices"]
    return tuple(c() if callable(c) else c)


# ---------------------------------------------------------------------------------------------------------
# The reference operator (numpy, float64, from scratch)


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
        out.append(np.where(gn < 0, gn, np.where(np.isnan(v), exit_value, v)))
    return np.stack(out)


def reference_backup(values: np.ndarray, system: System, grid: Grid, gamma: float) -> np.ndarray:
    """One application of T_γ in float64 numpy (the reference operator)."""
    g = np.asarray(system.margin(grid.states(np.float64), xp=np))
    return safety_backup(g, reference_next_values(values, system, grid).max(axis=0), gamma)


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
    status: str  #: "converged", "sign_stable", "horizon", "empty" or "max_iterations"
    message: str
    kernel: str | None  #: the sweep kernel that ran (None: not recorded, an old file)
    #: γ < 1: ‖T V − V‖∞ / (1 − γ) for the returned V, with T evaluated in float64 after the solve: a bound on
    #: ‖V − V*‖∞ that holds whatever the rounding of the sweeps (NaN where not computed)
    verified_bound: float = float("nan")
    box_exit_fraction: float = float("nan")  #: share of safe nodes with a successor leaving the box (g ≥ 0)
    box_face_fraction: float = float("nan")  #: share of safe nodes lying on a face of the box where g ≥ 0
    source: str | None = None  #: the file this solution was read from or written to
    sha256: str | None = None  #: content hash recorded in that file (see :mod:`hjverify.artifacts`)

    @property
    def gamma(self) -> float:
        return self.settings.gamma

    @property
    def horizon(self) -> int | None:
        return self.settings.horizon

    @property
    def last_change(self) -> float:
        return float(self.residuals[-1]) if len(self.residuals) else float("inf")

    @property
    def error_bound(self) -> float:
        """Bound on ‖V − V*‖∞: the float64-verified one where it was computed, else the a-posteriori
        γ/(1−γ)·‖V_k − V_{k−1}‖∞ of the sweeps (exact-arithmetic reasoning); inf for γ = 1 or no sweep."""
        if self.gamma >= 1.0 or not len(self.residuals):
            return float("inf")
        if np.isfinite(self.verified_bound):
            return float(self.verified_bound)
        q = self.settings.contraction
        return q / (1.0 - q) * self.last_change

    @property
    def margin(self) -> np.ndarray:
        """The margin g at every node, grid-shaped float64 (computed in chunks: no ``[N, d]`` state array)."""
        return node_margin(self.system, self.grid).reshape(self.grid.shape)

    @property
    def safe(self) -> np.ndarray:
        return self.values > 0

    @property
    def safe_fraction(self) -> float:
        return float(np.mean(self.values > 0))

    def operator(self, dtype: str | None = None) -> SweepKernel:
        """The reference (gather) operator of this solution's problem."""
        return get_kernel("gather")(self.system, self.grid, self.gamma, dtype or str(self.values.dtype))

    def q_values(self) -> np.ndarray:
        """Per-action Q_γ(s, a) = backup of the stored values, shape [n_actions, *grid.shape]."""
        import jax.numpy as jnp

        with x64_context(str(self.values.dtype)):
            q = self.operator().q_values(jnp.asarray(self.values.reshape(-1)))
            return np.asarray(q).reshape((-1, *self.grid.shape))

    def value_at(self, states: np.ndarray) -> np.ndarray:
        """Interpolated value at arbitrary states [..., d] (NaN outside the grid box)."""
        return interpolate(self.values, self.grid, states)

    def summary(self) -> dict:
        """What ``hjverify solve`` prints (a display, not the file format)."""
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
            "sweep_bound": (self.settings.contraction / (1.0 - self.settings.contraction) * self.last_change
                            if self.gamma < 1 else float("inf")),
            "safe_fraction": self.safe_fraction,
            "constraint_fraction": float(np.mean(node_margin(self.system, self.grid) >= 0)),
            "box_exit_fraction": self.box_exit_fraction,
            "box_face_fraction": self.box_face_fraction,
            "dtype": str(self.values.dtype),
            "kernel": self.kernel,
            "seconds": self.seconds,
        }

    def rows(self) -> list[tuple[str, object]]:
        """The labelled summary ``hjverify solve`` prints."""
        s = self.summary()
        return [("system", s["system"]), ("gamma", s["gamma"]), ("grid", "x".join(map(str, s["grid_shape"]))),
                ("dtype", s["dtype"]), ("kernel", s["kernel"]), ("iterations", s["iterations"]),
                ("converged", f"{s['converged']} ({s['status']}: {s['message']})"), ("error bound", s["error_bound"]),
                ("last change", s["last_change"]), ("safe fraction", s["safe_fraction"]),
                ("constraint fraction", s["constraint_fraction"]),
                ("safe nodes exiting box", s["box_exit_fraction"]), ("safe nodes on box face", s["box_face_fraction"]),
                ("solve seconds", s["seconds"])]

    def provenance(self) -> dict:
        """Where this solution comes from and how good it is: what a report cites."""
        return {
            "path": self.source,
            "sha256": self.sha256,
            "system": self.system.name,
            "gamma": self.gamma,
            "horizon": self.horizon,
            "grid_shape": list(self.grid.shape),
            "status": self.status,
            "success": bool(self.success),
            "message": self.message,
            "iterations": self.iterations,
            "error_bound": self.error_bound,
            "kernel": self.kernel,
            "dtype": self.settings.dtype,
        }


# ---------------------------------------------------------------------------------------------------------
# Solving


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
    (``success=False``), not raised; only bad input raises (:class:`InputError`, or :class:`ResourceError` for a
    grid that cannot fit).
    """
    settings = replace(settings or SolverSettings(), **overrides)
    grid = grid or Grid.for_system(system)
    if grid.ndim != system.state_dim:
        raise InputError(f"grid has {grid.ndim} axes, {system.name} has {system.state_dim} states", param="grid")
    if initial is not None and np.shape(initial) != grid.shape:
        raise InputError(f"initial values have shape {np.shape(initial)}, grid has {grid.shape}", param="initial")
    kernel = choose_kernel(system, settings)
    check_memory(system, grid, settings, kernel)
    t0 = time.perf_counter()
    with x64_context(settings.dtype):
        op = make_operator(system, grid, settings.gamma, settings.dtype, kernel, settings.steps)
        if settings.devices > 1:
            op.shard(settings.devices)
        values, residuals, done = _iterate(op, settings, initial, progress)
    box_exit = op.box_exit
    del op  # its tables are not needed by the float64 verification, which builds its own
    verified, polished = np.nan, 0
    if settings.gamma < 1 and len(residuals):
        budget = int(settings.max_iterations) - len(residuals) if done and settings.dtype == "float32" else 0
        values, extra, verified = verify_and_polish(system, grid, settings, kernel, values, budget,
                                                    progress=progress, done=len(residuals))
        residuals, polished = np.concatenate([residuals, extra]), len(extra)
    seconds = time.perf_counter() - t0
    status, success, message = _outcome(settings, residuals, done, values, verified, polished)
    exit_fraction, face_fraction = box_diagnostics(system, grid, box_exit, values)
    return Solution(
        system=system,
        grid=grid,
        settings=settings,
        values=values,
        iterations=len(residuals),
        residuals=residuals,
        seconds=seconds,
        success=success,
        status=status,
        message=message,
        kernel=kernel,
        verified_bound=float(verified),
        box_exit_fraction=exit_fraction,
        box_face_fraction=face_fraction,
    )


def choose_kernel(system: System, settings: SolverSettings) -> str:
    """The kernel that will run: the explicit choice, or for "auto" the system's preferred kernel (its compiled
    CPU twin when JAX runs on the CPU) if it can honour the settings (sharding, ordering), the gather otherwise.
    An explicit kernel that cannot honour them is refused, never silently replaced."""
    needs = []
    if settings.steps > 1:
        needs.append(("multistep", f"steps = {settings.steps}"))
    if settings.devices > 1:
        needs.append(("shardable", f"devices = {settings.devices}"))
    if settings.ordering == "gauss-seidel":
        needs.append(("gauss_seidel", "ordering = 'gauss-seidel'"))
    if settings.kernel == "auto":
        if settings.steps > 1:
            return "multistep"
        for name in dict.fromkeys([auto_kernel(system), system.preferred_kernel]):
            if all(getattr(get_kernel(name), cap) for cap, _ in needs):
                return name
        return "gather"
    cls = get_kernel(settings.kernel)
    for cap, what in needs:
        if not getattr(cls, cap):
            raise InputError(f"kernel {settings.kernel!r} does not support {what}; use kernel 'gather' or 'auto'",
                             param="kernel")
    return settings.kernel


def check_memory(system: System, grid: Grid, settings: SolverSettings, kernel: str) -> None:
    """Refuse (:class:`ResourceError`) a grid whose tables cannot fit, before anything is allocated."""
    need = get_kernel(kernel).estimate_bytes(system, grid, settings.dtype, steps=settings.steps)
    avail = settings.memory_limit or available_memory() * max(1, settings.devices)
    if need > avail:
        raise ResourceError(
            f"grid {'x'.join(map(str, grid.shape))} needs about {need / 2**30:.1f} GiB with kernel {kernel!r} but "
            f"{avail / 2**30:.1f} GiB is available; use fewer nodes, float32, or shard across devices",
            param="grid",
        )


def _iterate(op, settings: SolverSettings, initial, progress):
    """Run sweeps until the stop rule or the cap; return ``(values, residuals, stopped_by_rule)``.

    With tables sharded over the devices of several processes (``jax.distributed``), every process runs the same
    sweeps; the scalars of a sweep are replicated, and the values are gathered so that every process returns them.
    """
    import jax.numpy as jnp

    def host(x):  # x as a numpy array, gathered across processes where it spans several (exact: a copy)
        if getattr(x, "is_fully_addressable", True):
            return np.asarray(x)
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    if initial is None:
        v = op.initial()
    else:
        v = op.to_internal(jnp.asarray(np.asarray(initial, dtype=settings.dtype).reshape(-1)))
    step = op.make_gauss_seidel_step() if settings.ordering == "gauss-seidel" else op.make_step()
    cap = int(settings.max_iterations)
    if settings.horizon is not None:
        cap = min(cap, int(settings.horizon) // settings.steps)
    residuals: list[float] = []
    stable, done = 0, False
    # float32 sweeps cannot settle below their own rounding of the values (|V| <= max |g|); for γ < 1 they stop
    # there and the float64 verification polishes the rest (a float32 iteration can cycle by an ulp for ever)
    floor = 0.0
    if settings.gamma < 1.0 and np.dtype(settings.dtype).itemsize == 4:
        floor = 4.0 * float(np.finfo(np.float32).eps) * op.margin_bound()
    while len(residuals) < cap and not done:
        check_interrupt()  # Ctrl-C / SIGTERM raise here, in the main thread, between sweeps
        v, change, same = step(v)
        residuals.append(float(change))
        stable = stable + 1 if bool(same) else 0
        done = _should_stop(settings, residuals[-1], stable) or residuals[-1] <= floor
        if progress is not None and (len(residuals) % settings.chunk == 0 or done):
            progress(len(residuals), residuals[-1])
    values = host(op.to_natural(v)).reshape(op.grid.shape)
    return values, np.asarray(residuals, dtype=np.float64), done


def _should_stop(settings: SolverSettings, change: float, stable: int) -> bool:
    """The stop rule: the a-posteriori bound for γ < 1; for γ = 1 an exact fixed point, or a stable safe set
    (never before the horizon, when one is set: only an exact fixed point ends an H-step value early)."""
    if settings.gamma < 1.0:
        q = settings.contraction
        return change <= settings.tol * (1.0 - q) / q
    if settings.horizon is not None:
        return change == 0.0
    return change == 0.0 or (stable >= settings.sign_patience and change <= settings.tol)


def verify_and_polish(system: System, grid: Grid, settings: SolverSettings, kernel: str, values: np.ndarray,
                      polish: int, progress: Callable[[int, float], None] | None = None, done: int = 0):
    """Evaluate ``T`` in float64 at the result; while the bound misses ``tol``, take up to ``polish`` more
    sweeps in float64 (float32 rounding can stall the sweeps above the tolerance). ``progress(k, change)`` sees
    each polishing sweep, numbered after the ``done`` sweeps before it.

    Returns ``(values, extra_residuals, verified_bound)``, with ``verified_bound = ‖T V − V‖∞ / (1 − γ)`` for the
    returned ``V``: by the contraction, a bound on ``‖V − V*‖∞`` that does not rely on the sweeps' rounding.
    """
    import jax.numpy as jnp

    q = settings.contraction
    extra: list[float] = []
    with x64_context("float64"):
        op = make_operator(system, grid, settings.gamma, "float64", kernel, settings.steps)
        step = op.make_step()
        flat = values.reshape(-1)  # host kernels convert while permuting: one float64 copy, not three
        v = op.to_internal(flat if op.host_arrays else jnp.asarray(flat.astype(np.float64)))
        vn, change, _ = step(v)
        while float(change) / (1.0 - q) > settings.tol and len(extra) < polish:
            check_interrupt()
            v = vn
            extra.append(float(change))
            vn, change, _ = step(v)
            if progress is not None:
                progress(done + len(extra), float(change))
        del vn  # the unaccepted sweep: free it before the result is permuted back
        out = values if not extra else np.asarray(op.to_natural(v)).reshape(grid.shape)
    return out, np.asarray(extra), float(change) / (1.0 - q)


def _outcome(settings: SolverSettings, residuals: np.ndarray, done: bool, values: np.ndarray, verified: float,
             polished: int = 0):
    """``(status, success, message)`` of a finished iteration."""
    gamma = settings.gamma
    total = len(residuals)
    last = float(residuals[-1]) if total else float("inf")
    empty = not np.any(values > 0)
    if done and gamma < 1.0 and verified > settings.tol:
        return "max_iterations", False, (
            f"stopped at max_iterations={total} while polishing in float64; the float64-verified error bound "
            f"{verified:.3g} exceeds tol {settings.tol:g}"
        )
    q = settings.contraction
    if done and gamma < 1.0:
        polish = (f"; the last {polished} sweeps in float64, since {settings.dtype} rounding stalled above the "
                  "tolerance" if polished else "")
        return "converged", True, f"error bound {verified:.3g} <= tol {settings.tol:g} (verified in float64{polish})"
    steps = f" of {settings.steps} steps each" if settings.steps > 1 else ""
    at_horizon = settings.horizon is not None and total * settings.steps == int(settings.horizon)
    if gamma == 1.0 and empty and (done or at_horizon):
        return "empty", False, (
            f"the safe set is empty after {total} sweeps{steps}: on this grid the undiscounted interpolating iteration "
            "leaves no state with a positive value (value leaks through interpolation), so it says nothing about "
            "which states are safe; use certified verdicts (hjverify certify) or a finer grid"
        )
    if done and last == 0.0 and settings.horizon is not None:
        return "converged", True, (f"exact fixed point after {total} sweeps, before the horizon "
                                   f"{settings.horizon}: it is also the {settings.horizon}-step value")
    if done and last == 0.0:
        return "converged", True, "exact fixed point (no value changed in the last sweep)"
    if done:
        return "sign_stable", True, (
            f"safe set unchanged for {settings.sign_patience} sweeps; last sup-norm change {last:.3g} "
            "(no error bound without discount)"
        )
    if at_horizon:
        return "horizon", True, (
            f"{settings.horizon}-step value ({total} sweeps{steps}; finite horizon, the undiscounted iteration is "
            f"cut there); last sup-norm change {last:.3g}"
        )
    message = f"stopped at max_iterations={total}; last sup-norm change {last:.3g}"
    rounding = float(np.finfo(np.float32).eps) * float(np.max(np.abs(values)))
    needed = settings.tol * (1.0 - q) / q if gamma < 1.0 else settings.tol
    if settings.dtype == "float32" and gamma < 1.0 and needed < 4 * rounding:
        message += (
            f" (the change needed, {needed:.2g}, is near float32 rounding of the values, {rounding:.2g}; "
            "use dtype float64 for this tolerance)"
        )
    return "max_iterations", False, message


def box_diagnostics(system: System, grid: Grid, box_exit: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """``(exit, face)``: shares of the safe nodes with a successor that leaves the box, and on a face of the box
    where g ≥ 0 (faces that bound the constraint set itself are not artefacts of the box). Computed in chunks of
    nodes, so no per-node temporary is larger than a chunk."""
    flat = values.reshape(-1)
    n_safe = n_exit = n_face = 0
    for s in range(0, grid.size, CHUNK):
        e = min(grid.size, s + CHUNK)
        safe = flat[s:e] > 0
        idx = np.unravel_index(np.arange(s, e), grid.shape)
        face = np.zeros(e - s, bool)
        for k, n in enumerate(grid.shape):
            if not grid.periodic[k]:  # a periodic axis has no face
                face |= (idx[k] == 0) | (idx[k] == n - 1)
        g = np.asarray(system.margin(chunk_states(grid, s, e), xp=np))
        n_safe += int(safe.sum())
        n_exit += int((safe & box_exit[s:e]).sum())
        n_face += int((safe & face & (g > 0)).sum())
    n_safe = max(n_safe, 1)
    return n_exit / n_safe, n_face / n_safe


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
    return host_memory()

