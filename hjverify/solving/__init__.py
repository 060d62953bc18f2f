"""Solving: grid value iteration of the discounted safety Bellman equation (see ``README.md`` in this folder).

``grid`` and ``interpolation`` (nodes and the multilinear interpolant), ``bellman`` (the one backup), ``kernels``
(the sweeps), ``solver`` (``SolverSettings``, ``solve`` -> ``Solution``), ``distributed`` (across processes).
"""

from .bellman import BELLMAN_FORM, safety_backup
from .grid import Grid
from .solver import SUCCESSOR_RULE, Solution, SolverSettings, solve

__all__ = ["BELLMAN_FORM", "SUCCESSOR_RULE", "Grid", "Solution", "SolverSettings", "safety_backup", "solve"]
