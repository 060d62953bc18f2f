"""Double integrator: a validation system whose discrete viability kernel is known exactly.

## State

| index | name | meaning  | unit | default grid |
|-------|------|----------|------|--------------|
| 0     | p    | position | m    | [−1.2, 1.2]  |
| 1     | v    | velocity | m/s  | [−2, 2]      |

## Actions

| index | u (m/s²) |
|-------|----------|
| 0     | −1       |
| 1     | 0        |
| 2     | +1       |

## Dynamics and margin

``p ← p + τv``, ``v ← v + τu`` with τ = 0.05 s; ``g = 1 − |p|`` (safe set |p| ≤ 1).

## Exact answer

A state is in the discrete viability kernel iff |p| ≤ 1 and the braking trajectory (u = −sign v until v changes
sign) never leaves [−1, 1]: braking is the best way to stop, so if it fails every policy fails. See
:func:`exact_kernel`. The continuous-time limit is ``−1 ≤ p + v|v|/2 ≤ 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import PlotSpec, StateVar, System


@dataclass(frozen=True)
class DoubleIntegratorParams:
    tau: float = 0.05  #: s, time step
    u_max: float = 1.0  #: m/s², acceleration magnitude
    p_max: float = 1.0  #: m, |p| beyond this is failure


class DoubleIntegrator(System):
    name = "double-integrator"
    action_labels = ("accelerate −", "coast", "accelerate +")
    plot = PlotSpec(axes=(0, 1))
    bench_grids = ((201, 201), (801, 801))
    viability_cells = (384, 640)

    def __init__(self, params: DoubleIntegratorParams | None = None):
        self.params = params or DoubleIntegratorParams()
        self.state_vars = (
            StateVar("p", "m", -1.2, 1.2, 101),
            StateVar("v", "m/s", -2.0, 2.0, 101),
        )

    @property
    def actions(self) -> np.ndarray:
        u = self.params.u_max
        return np.array([[-u], [0.0], [u]])

    def step(self, state, action: int, xp=np):
        p, v = state[..., 0], state[..., 1]
        u = (int(action) - 1) * self.params.u_max
        tau = self.params.tau
        return xp.stack([p + tau * v, v + tau * u], axis=-1)

    def constraint_box(self):
        return np.array([-self.params.p_max, -np.inf]), np.array([self.params.p_max, np.inf])

    def margin(self, state, xp=np):
        return self.params.p_max - xp.abs(state[..., 0])

    def exact_kernel(self, states: np.ndarray, max_steps: int | None = None) -> np.ndarray:
        """Exact membership of ``states`` ([..., 2]) in the discrete viability kernel (boolean array).

        Simulates the braking policy in float64 until the velocity changes sign (or reaches 0).
        """
        prm = self.params
        s = np.asarray(states, dtype=np.float64)
        p = s[..., 0].copy()
        v = s[..., 1].copy()
        ok = np.abs(p) <= prm.p_max
        sign0 = np.sign(v)
        active = sign0 != 0
        if max_steps is None:
            max_steps = int(np.ceil(np.max(np.abs(v)) / (prm.u_max * prm.tau))) + 2 if v.size else 0
        for _ in range(max_steps):
            if not active.any():
                break
            p = np.where(active, p + prm.tau * v, p)
            v = np.where(active, v - prm.tau * prm.u_max * sign0, v)
            ok &= ~active | (np.abs(p) <= prm.p_max)
            active &= np.sign(v) == sign0
        return ok
