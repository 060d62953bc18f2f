"""CartPole's separable structure, which the ``separable`` and ``cpu-separable`` kernels exploit.

``x' = x + τẋ`` is a uniform shift along x that depends on ẋ only (the same for every action);
``ẋ' = ẋ + τẍ(θ, θ̇, a)`` is a uniform shift along ẋ that depends on (θ, θ̇) only; (θ', θ̇') depend on (θ, θ̇)
only. The tensor-product interpolation then factors into a 4-point stencil on the (θ, θ̇) plane (shared by every
(x, ẋ)) and two 2-point shifts along ẋ and x. :func:`check_separable` verifies the structure numerically against
``system.step``; a system that does not have it is refused.
"""

from __future__ import annotations

import numpy as np

from ...errors import InputError
from ..grid import Grid
from ..interpolation import corner_weight, corners, stencil


def check_separable(system, grid: Grid) -> None:
    """Raise :class:`InputError` unless ``system`` has the separable structure on ``grid``'s box."""
    if grid.ndim != 4:
        raise InputError(f"kernel 'separable' needs a 4-D CartPole-like system, {system.name} has {grid.ndim} "
                         "axes; use kernel 'fused'", param="kernel")
    if grid.any_periodic:
        raise InputError("the separable kernels do not wrap periodic axes; use kernel 'fused'", param="kernel")
    probe = np.random.default_rng(0).uniform(np.array(grid.low), np.array(grid.high), size=(512, 4))
    gains = [tau_x(system, a) for a in range(system.n_actions)]
    if not np.allclose(gains, gains[0], rtol=0, atol=1e-12):  # the x shift is shared by every action
        raise InputError(f"{system.name}'s x' = x + τ·ẋ has a gain τ that depends on the action ({gains}); the "
                         "separable kernels share one x shift; use kernel 'fused'", param="kernel")
    for a in range(system.n_actions):
        full = np.asarray(system.step(probe, a, xp=np))
        pz = probe.copy()
        pz[:, :2] = 0.0
        part = np.asarray(system.step(pz, a, xp=np))
        gain = tau_x(system, a)
        pred = np.stack([probe[:, 0] + gain * probe[:, 1], probe[:, 1] + part[:, 1], part[:, 2], part[:, 3]], -1)
        if not np.allclose(full, pred, rtol=0, atol=1e-9):
            raise InputError(f"{system.name} does not have the separable CartPole structure; use kernel 'fused'",
                             param="kernel")


def tau_x(system, a: int) -> float:
    """The coefficient of ẋ in x' (τ for CartPole), read off the system's own step."""
    one = np.asarray(system.step(np.array([[0.0, 1.0, 0.0, 0.0]]), a, xp=np))
    zero = np.asarray(system.step(np.array([[0.0, 0.0, 0.0, 0.0]]), a, xp=np))
    return float((one - zero)[0, 0])


def plane_stencil(system, grid: Grid, dtype: str):
    """``(plane, p_idx [A, 4, P] int32, p_w [A, 4, P], successors)``: the (θ, θ̇) plane's nodes (at x = ẋ = 0),
    the 4-corner stencil of every plane node's successor under every action, and the successors themselves
    (``[A][P, 4]``, from the system's own step)."""
    nw = grid.shape[3]
    ax = grid.axes
    T, W = np.meshgrid(ax[2], ax[3], indexing="ij")
    plane = np.stack([np.zeros_like(T), np.zeros_like(T), T, W], axis=-1).reshape(-1, 4)
    sub = Grid(grid.low[2:], grid.high[2:], grid.shape[2:])
    p_idx, p_w, nexts = [], [], []
    for a in range(system.n_actions):
        nxt = np.asarray(system.step(plane, a, xp=np), dtype=np.float64)
        lower, frac, _ = stencil(sub, nxt[:, 2:])  # θ-θ̇ stencil (2-D), 4 corners
        base = lower[:, 0] * nw + lower[:, 1]
        cs = corners(2)
        p_idx.append(np.stack([base + c0 * nw + c1 for c0, c1 in cs]).astype(np.int32))
        p_w.append(np.stack([corner_weight(frac.T, c) for c in cs]).astype(dtype))
        nexts.append(nxt)
    return plane, np.stack(p_idx), np.stack(p_w), nexts


__all__ = ["check_separable", "plane_stencil", "tau_x"]
