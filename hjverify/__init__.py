"""hjverify: Hamilton-Jacobi reachability ground truth and verification of learned safety critics.

Public surface::

    from hjverify import get_system, Grid, solve, SolverSettings, save_solution, load_solution
"""

from __future__ import annotations

__version__ = "0.1.0"

from .artifacts import load_solution, save_solution
from .grid import Grid
from .solver import Solution, SolverSettings, solve
from .systems import available as available_systems
from .systems import get_system


def _register() -> None:
    from .envs import register_envs

    register_envs()


_register()

__all__ = [
    "Grid",
    "Solution",
    "SolverSettings",
    "available_systems",
    "get_system",
    "load_solution",
    "save_solution",
    "solve",
]
