"""A Dubins car avoiding a disk: the "hello world" of HJ reachability, as an hjverify system in its own package.

A car moves at constant speed ``v`` in the plane and turns at one of three rates ``{−ω, 0, +ω}``; it must never
enter a disk of radius ``R`` centred at ``(cx, cy)``.

| index | name  | meaning               | unit | default grid                 |
|-------|-------|-----------------------|------|------------------------------|
| 0     | x     | position              | m    | [−5, 5], 81 nodes            |
| 1     | y     | position              | m    | [−5, 5], 81 nodes            |
| 2     | theta | heading (periodic)    | rad  | [−π, π), 48 nodes, periodic  |

Dynamics (explicit Euler, ``dt``): ``x' = x + dt·v·cos θ``, ``y' = y + dt·v·sin θ``, ``θ' = θ + dt·u`` — the
heading is not wrapped (the grid wraps it). Margin: ``g = |(x, y) − (cx, cy)| − R`` (metres). There is no
Gymnasium environment; certification, the grid and the audit's certified rates need none.

Install with ``pip install -e examples/dubins_car``; the entry point makes ``hjverify solve dubins`` work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hjverify.systems import PlotSpec, StateVar, System, register


@dataclass(frozen=True)
class DubinsParams:
    v: float = 1.0  #: m/s, speed
    omega: float = 1.0  #: rad/s, largest turn rate
    dt: float = 0.1  #: s, time step
    radius: float = 1.0  #: m, the obstacle's radius
    cx: float = 0.0  #: m, the obstacle's centre
    cy: float = 0.0  #: m
    half_width: float = 5.0  #: m, the default grid is [−half_width, half_width]² in the plane


class Dubins(System):
    name = "dubins"
    action_labels = ("turn right", "straight", "turn left")
    plot = PlotSpec(axes=(0, 1), cuts={2: (0.0, np.pi / 2)})
    verdict_slice = ((0, 1), {2: 0.0})
    viability_cells = (128, 128, 64)

    def __init__(self, params: DubinsParams | None = None):
        self.params = params or DubinsParams()
        w = self.params.half_width
        self.state_vars = (
            StateVar("x", "m", -w, w, 81),
            StateVar("y", "m", -w, w, 81),
            StateVar("theta", "rad", -np.pi, np.pi, 48, periodic=True),
        )

    @property
    def actions(self) -> np.ndarray:
        return np.array([[-self.params.omega], [0.0], [self.params.omega]])

    def step(self, state, action: int, xp=np):
        p = self.params
        x, y, th = state[..., 0], state[..., 1], state[..., 2]
        u = (int(action) - 1) * p.omega
        return xp.stack([x + p.dt * p.v * xp.cos(th), y + p.dt * p.v * xp.sin(th), th + p.dt * u], axis=-1)

    def margin(self, state, xp=np):
        p = self.params
        return xp.hypot(state[..., 0] - p.cx, state[..., 1] - p.cy) - p.radius


register(Dubins)  # `import hjverify_dubins` is enough; an installed package is also found by its entry point

__all__ = ["Dubins", "DubinsParams"]
