"""Multilinear interpolation on a :class:`~hjverify.grid.Grid`.

``stencil`` finds, for each query point, the lower corner of its cell and the fractional position inside it
(wrapping on periodic axes); ``interpolate`` combines the ``2^d`` corner values with the tensor-product weights. The weights are non-negative
and sum to one (a convex combination), which is why the grid Bellman operator keeps the monotonicity and
γ-contraction of the continuous one.

Off-domain points: :func:`interpolate` returns NaN (never extrapolates silently). What the *solver* does with a
successor that leaves the box is a separate, documented rule (:data:`hjverify.solver.SUCCESSOR_RULE`).
"""

from __future__ import annotations

import itertools

import numpy as np

from ..errors import InputError
from .grid import Grid


def stencil(grid: Grid, points: np.ndarray):
    """Cell corners and fractions of ``points`` (shape ``[..., d]``, float64 recommended).

    Returns:
        lower: int64 ``[..., d]``, index of the cell's lower corner, in ``[0, n_k − 2]`` (``[0, n_k − 1]`` on a
            periodic axis, whose last cell joins node ``n_k − 1`` to node 0).
        frac: float ``[..., d]`` in ``[0, 1]``, position inside the cell (clipped for outside points).
        inside: bool ``[...]``, the point lies in the closed grid box (periodic axes: wherever it is finite).
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(grid.shape)
    inside = grid.contains(p)
    u = (p - np.asarray(grid.low)) / grid.spacing  # continuous index
    if grid.any_periodic:
        per = np.asarray(grid.periodic)
        with np.errstate(invalid="ignore"):
            u = np.where(per, np.mod(u, n), u)
    top = n - 2 + np.asarray(grid.periodic, dtype=int)
    lower = np.clip(np.floor(np.nan_to_num(u)), 0, top).astype(np.int64)
    frac = np.clip(u - lower, 0.0, 1.0)
    return lower, frac, inside


def corner_index(grid: Grid, lower: np.ndarray, corner: tuple[int, ...]) -> tuple:
    """Per-axis node indices of one corner of the cells with lower corners ``lower`` (wrapped on periodic axes)."""
    return tuple((lower[..., k] + c) % n if p else lower[..., k] + c
                 for k, (c, n, p) in enumerate(zip(corner, grid.shape, grid.periodic)))


def corners(d: int) -> list[tuple[int, ...]]:
    """The ``2^d`` corner offsets of a cell, in a fixed order."""
    return list(itertools.product((0, 1), repeat=d))


def corner_weight(fracs, corner: tuple[int, ...]):
    """Tensor-product weight of one cell corner: ``∏_k (frac_k if corner_k else 1 − frac_k)``.

    ``fracs`` is a sequence of per-axis fractions (arrays of one shape, numpy or JAX), e.g. ``frac.T`` for a
    ``[..., d]`` array or a ``[d, M]`` table.
    """
    w = None
    for f, bit in zip(fracs, corner):
        wk = f if bit else 1.0 - f
        w = wk if w is None else w * wk
    return w


def interpolate(values: np.ndarray, grid: Grid, points: np.ndarray) -> np.ndarray:
    """Multilinear interpolant of ``values`` (shape ``grid.shape``) at ``points`` ``[..., d]``; NaN outside."""
    values = np.asarray(values)
    if values.shape != grid.shape:
        raise InputError(f"values have shape {values.shape}, grid has {grid.shape}", param="values")
    lower, frac, inside = stencil(grid, points)
    fracs = [frac[..., k] for k in range(grid.ndim)]
    out = np.zeros(lower.shape[:-1], dtype=np.result_type(values.dtype, np.float64))
    for c in corners(grid.ndim):
        out = out + corner_weight(fracs, c) * values[corner_index(grid, lower, c)]
    return np.where(inside, out, np.nan)
