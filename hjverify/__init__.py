"""hjverify: Hamilton-Jacobi reachability ground truth and verification of learned safety critics.

Public surface::

    from hjverify import get_system, Grid, solve, SolverSettings, save_solution, load_solution

The path of one result: :func:`solve` (``solver``, sweeping with a kernel of ``kernels``) returns a
:class:`Solution`; ``artifacts`` writes and reads it; ``audit`` compares a critic (``critics``) with two solutions
and returns an ``AuditReport``, which ``report`` renders. Errors are in ``errors``.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .artifacts import load_solution, save_solution
from .errors import ArtifactError, CheckpointError, CriticError, HjverifyError, InputError, ResourceError
from .grid import Grid
from .solver import Solution, SolverSettings, solve
from .systems import available as available_systems
from .systems import get_system


def __getattr__(name):  # heavier parts load on first use
    if name == "SafetyShield":
        from .shield import SafetyShield

        return SafetyShield
    if name == "SafetyFilter":
        from .safety_filter import SafetyFilter

        return SafetyFilter
    if name == "certify":
        from .certify import certify

        return certify
    raise AttributeError(f"module 'hjverify' has no attribute {name!r}")


def _register() -> None:
    from .envs import register_envs

    register_envs()


_register()

__all__ = [
    "ArtifactError",
    "CheckpointError",
    "CriticError",
    "Grid",
    "HjverifyError",
    "InputError",
    "ResourceError",
    "SafetyFilter",
    "SafetyShield",
    "Solution",
    "SolverSettings",
    "available_systems",
    "certify",
    "get_system",
    "load_solution",
    "save_solution",
    "solve",
]
