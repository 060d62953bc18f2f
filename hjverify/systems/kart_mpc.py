"""A model-predictive racing controller for the kart: a nominal policy that pushes the limits.

A filter is judged by what it does to a controller that drives at the edge, not only to a uniformly random one.
:class:`KartRacingMPC` solves, at every step, a nonlinear program over the kart's own model (``systems/kart.py``)
with casadi and ipopt: over ``horizon`` control periods (default 10 = 1 s) it maximises the progress along the
centre line, ``Σ Δs``, subject to the RK4 step of the kinematic bicycle, the speed bounds, and the track and
heading limits of the margin (``|e_y| ≤ w − tightening``, ``|e_ψ| ≤ ψ_max·(1 − tightening/w)``); the limits are soft
(a slack with a quadratic penalty of 1000 per m²) so the program is always feasible. Steering and acceleration are
continuous in ``[−0.45, 0.45]`` rad × ``[−6, 2.5]`` m/s²; the first control of the solution is mapped to the
nearest of the 15 actions (steering and acceleration each to their nearest level).

Two approximations make it a realistic, imperfect nominal policy, and are the reason it can fail: the tyres'
friction limit ``clip(tan δ / L, ±a_lat/v²)`` is smoothed to ``k·tanh(tan δ / (L k))`` (``k = a_lat/v²``), so
the program is smooth, and the executed action is the quantised one, not the optimum. With ``tightening = 0`` (the
default: the limits of the margin itself) it races at the edge of the track and fails in some episodes; with 0.1 m
it kept 10 of 10 episodes from the reset distribution on the track (about 326 m in 30 s) in a first trial.
Each solve starts from the state held still (the rows a caller passes are independent episodes) and takes
about 10–30 ms on one core.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .kart import ACCELERATION, STEERING, Kart


class KartRacingMPC:
    """``policy(obs [B, 3]) -> actions [B]`` (a nominal policy; see the module docstring)."""

    def __init__(self, system: Kart, horizon: int = 10, tightening: float = 0.0, max_iter: int = 60):
        if not isinstance(system, Kart):
            raise InputError(f"the racing MPC drives the kart, not {system.name!r}", param="nominal")
        if not (isinstance(horizon, (int, np.integer)) and 1 <= horizon <= 100):
            raise InputError(f"MPC horizon must be 1 to 100 steps, got {horizon!r}", param="horizon")
        if not (0.0 <= float(tightening) < system.params.width):
            raise InputError(f"MPC tightening must be in [0, {system.params.width:g}) m, got {tightening!r}",
                             param="tightening")
        self.system, self.horizon, self.tightening = system, int(horizon), float(tightening)
        self._build(max_iter)

    def describe(self) -> dict:
        return {"kind": "racing MPC (casadi + ipopt)", "horizon_steps": self.horizon,
                "tightening_m": self.tightening, "objective": "progress along the centre line",
                "no_solution": "straight ahead, coasting"}

    def _build(self, max_iter: int) -> None:
        import casadi as ca

        p, n, h = self.system.params, self.horizon, self.system.params.dt

        def deriv(x, u):
            ey, ep, v = x[0], x[1], x[2]
            k = p.a_lat / v**2
            kappa = k * ca.tanh(ca.tan(u[0]) / (p.wheelbase * k))  # the friction limit, smoothed
            s_dot = v * ca.cos(ep) / (1 - p.curvature * ey)
            return ca.vertcat(v * ca.sin(ep), v * kappa - p.curvature * s_dot, u[1]), s_dot

        X, U = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
        k1, s1 = deriv(X, U)
        k2, s2 = deriv(X + h / 2 * k1, U)
        k3, s3 = deriv(X + h / 2 * k2, U)
        k4, s4 = deriv(X + h * k3, U)
        step = ca.Function("step", [X, U], [X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), h / 6 * (s1 + 2 * s2 + 2 * s3 + s4)])
        opti = ca.Opti()
        x, u, slack, x0 = opti.variable(3, n + 1), opti.variable(2, n), opti.variable(n), opti.parameter(3)
        w = p.width - self.tightening
        psi = p.psi_max * (1.0 - self.tightening / p.width)
        progress = 0
        opti.subject_to(x[:, 0] == x0)
        for k in range(n):
            nxt, ds = step(x[:, k], u[:, k])
            opti.subject_to(x[:, k + 1] == nxt)
            progress += ds
            opti.subject_to(opti.bounded(-w - slack[k], x[0, k + 1], w + slack[k]))
            opti.subject_to(opti.bounded(-psi - slack[k], x[1, k + 1], psi + slack[k]))
            opti.subject_to(opti.bounded(p.v_min, x[2, k + 1], p.v_max))
        opti.subject_to(opti.bounded(STEERING[0], u[0, :], STEERING[-1]))
        opti.subject_to(opti.bounded(ACCELERATION[0], u[1, :], ACCELERATION[-1]))
        opti.subject_to(slack >= 0)
        opti.minimize(-progress + 1e3 * ca.sumsqr(slack) + 0.01 * ca.sumsqr(u[0, 1:] - u[0, :-1]))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": max_iter, "tol": 1e-6,
                                                      "sb": "yes"})
        self._opti, self._x, self._u, self._x0 = opti, x, u, x0

    def control(self, state: np.ndarray) -> np.ndarray:
        """The continuous ``(δ, a)`` of the first step for one state, solved from the state held still."""
        opti, x, u = self._opti, self._x, self._u
        s = np.clip(np.asarray(state, np.float64), [-np.inf, -np.inf, self.system.params.v_min],
                    [np.inf, np.inf, self.system.params.v_max])
        opti.set_value(self._x0, s)
        opti.set_initial(x, np.repeat(s[:, None], self.horizon + 1, axis=1))
        opti.set_initial(u, 0.0)
        try:
            us = opti.solve().value(u)
        except RuntimeError:  # ipopt did not converge (iteration limit, restoration failed): its last iterate
            us = opti.debug.value(u)
        first = np.asarray(us, np.float64).reshape(2, self.horizon)[:, 0].copy()
        return first if np.all(np.isfinite(first)) else np.zeros(2)  # no usable iterate: straight, coasting

    @staticmethod
    def nearest_action(control: np.ndarray) -> int:
        """The index ``3·j + k`` of the steering and acceleration levels nearest to ``(δ, a)``."""
        j = int(np.argmin(np.abs(np.asarray(STEERING) - control[0])))
        k = int(np.argmin(np.abs(np.asarray(ACCELERATION) - control[1])))
        return len(ACCELERATION) * j + k

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """One solve per row, each from the state held still (rows are independent episodes)."""
        obs = np.atleast_2d(np.asarray(obs, np.float64))
        return np.array([self.nearest_action(self.control(s)) for s in obs], np.int64)


__all__ = ["KartRacingMPC"]
