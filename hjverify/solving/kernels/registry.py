"""Sweep kernels by name: what ``SolverSettings(kernel=...)``, the command line and the benchmark choose from.

Entries are ``"module:Class"`` references (:mod:`hjverify.entrypoints`), so naming the kernels imports neither JAX
nor numba; a kernel's module is imported when the kernel is first built. Add one with :func:`register_kernel`.
"""

from __future__ import annotations

from ...entrypoints import is_reference, load
from ...errors import InputError
from ..grid import Grid
from .base import SweepKernel

_JAX = "hjverify.solving.kernels.jax"
_CPU = "hjverify.solving.kernels.cpu"

#: Every sweep kernel, name -> ``"module:Class"``. The reference is "gather"; ``System.preferred_kernel`` names the
#: fast one for a system.
KERNELS: dict[str, str] = {
    "gather": f"{_JAX}:GatherOperator",
    "fused": f"{_JAX}:FusedGatherOperator",
    "weights": f"{_JAX}:WeightsOperator",
    "separable": f"{_JAX}:SeparableOperator",
    "multistep": f"{_JAX}:MultiStepOperator",
    "cpu-separable": f"{_CPU}:CpuSeparableOperator",
    "cpu-gather": f"{_CPU}:CpuGatherOperator",
}

#: The compiled CPU twin of each JAX kernel: what ``kernel="auto"`` runs when JAX computes on the CPU.
CPU_TWINS = {"separable": "cpu-separable", "fused": "cpu-gather", "gather": "cpu-gather"}

_LOADED: dict[str, type[SweepKernel]] = {}


def register_kernel(kernel, name: str | None = None) -> None:
    """Register a :class:`SweepKernel` subclass (under its ``name``) or a ``"module:Class"`` reference (under
    ``name``)."""
    if isinstance(kernel, str):
        if not (name and is_reference(kernel)):
            raise InputError("register_kernel(reference, name) needs a 'module:Class' reference and a name",
                             param="kernel")
        KERNELS[name] = kernel
        _LOADED.pop(name, None)
        return
    if not (isinstance(kernel, type) and issubclass(kernel, SweepKernel)):
        raise InputError(f"register_kernel() takes a SweepKernel subclass, got {kernel!r}", param="kernel")
    name = name or kernel.name
    KERNELS[name] = f"{kernel.__module__}:{kernel.__qualname__}"
    _LOADED[name] = kernel


def kernel_names() -> list[str]:
    """Names accepted by ``SolverSettings.kernel`` besides ``"auto"``."""
    return list(KERNELS)


def get_kernel(name: str) -> type[SweepKernel]:
    """The kernel class registered under ``name`` (its module is imported on first use)."""
    if name not in KERNELS:
        raise InputError(f"unknown kernel {name!r}; choose auto or one of: {', '.join(KERNELS)}", param="kernel")
    if name not in _LOADED:
        cls = load(KERNELS[name], f"kernel {name!r}", param="kernel")
        if not (isinstance(cls, type) and issubclass(cls, SweepKernel)):
            raise InputError(f"kernel {name!r} ({KERNELS[name]}) is not a SweepKernel subclass", param="kernel")
        _LOADED[name] = cls
    return _LOADED[name]


def auto_kernel(system) -> str:
    """The kernel ``"auto"`` means for ``system``: its preferred JAX kernel on an accelerator, that kernel's
    compiled CPU twin when JAX runs on the CPU."""
    import jax

    name = system.preferred_kernel
    if jax.default_backend() == "cpu" and name in CPU_TWINS:
        return CPU_TWINS[name]
    return name


def make_operator(system, grid: Grid, gamma: float, dtype: str = "float32", kernel: str = "gather",
                  steps: int = 1) -> SweepKernel:
    """Build the kernel ``kernel`` (a registered name, or "auto" for the system's preferred one) on ``grid``."""
    name = auto_kernel(system) if kernel == "auto" else kernel
    return get_kernel(name)(system, grid, gamma, dtype, steps)


__all__ = ["CPU_TWINS", "KERNELS", "auto_kernel", "get_kernel", "kernel_names", "make_operator", "register_kernel"]
