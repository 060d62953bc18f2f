"""Gymnasium's Pendulum-v1 with three torques, kept near upright: a system linked to another package's environment.

Provenance: ``gymnasium.envs.classic_control.pendulum.PendulumEnv.step`` (Gymnasium 1.x), line for line; the
environment is Gymnasium's own (``Pendulum-v1``), reached through :class:`PendulumLink`. This module uses only
hjverify's public extension points — it is the example to copy for a system whose environment lives elsewhere.

## State

| index | name      | meaning                           | unit  | default grid                      |
|-------|-----------|-----------------------------------|-------|-----------------------------------|
| 0     | theta     | angle from upright (periodic)     | rad   | [−π, π), 72 nodes, periodic       |
| 1     | theta_dot | angular velocity (clipped to ±8)  | rad/s | [−8, 8], 65 nodes                 |

The environment does not wrap θ; the grid does (``StateVar(periodic=True)``).

## Actions

| index | torque (N·m) |
|-------|--------------|
| 0     | −2           |
| 1     | 0            |
| 2     | +2           |

## Dynamics (Gymnasium's semi-implicit Euler, dt = 0.05 s)

    θ̇' = clip(θ̇ + (3g/(2l)·sin θ + 3/(m l²)·u)·dt, −8, 8);   θ' = θ + θ̇'·dt

## Margin and failure

``g = θ_max − |angle_normalize(θ)|`` with θ_max = 0.6 rad: the pendulum must stay within 0.6 rad of upright.
Pendulum-v1 never terminates; the link declares failure where ``g < 0`` (the default rule). With a maximal torque
of 2 N·m the pendulum can only be held within about ±0.41 rad of upright (where ``15·sin θ < 6``).

## Version history

* v1 (hjverify 0.1): first version.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import PlotSpec, StateVar, System
from .env import EnvLink


@dataclass(frozen=True)
class PendulumParams:
    """Pendulum-v1's constants and the safety limit."""

    g: float = 10.0  #: m/s², Pendulum-v1's default
    m: float = 1.0  #: kg
    l: float = 1.0  #: m
    dt: float = 0.05  #: s
    max_speed: float = 8.0  #: rad/s, θ̇ is clipped to ±this
    max_torque: float = 2.0  #: N·m, the torques are {−max, 0, +max}
    theta_max: float = 0.6  #: rad, |angle_normalize(θ)| beyond this is failure


def angle_normalize(x, xp=np):
    """Gymnasium's ``angle_normalize``: ``((x + π) mod 2π) − π``."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class Pendulum(System):
    name = "pendulum"
    action_labels = ("torque −", "no torque", "torque +")
    env_id = "Pendulum-v1"  # Gymnasium's own environment
    env_link = "hjverify.systems.pendulum:PendulumLink"
    episode_steps = 200  # Pendulum-v1's time limit
    plot = PlotSpec(axes=(0, 1))
    viability_cells = (288, 256)

    def __init__(self, params: PendulumParams | None = None):
        self.params = params or PendulumParams()
        p = self.params
        self.state_vars = (
            StateVar("theta", "rad", -np.pi, np.pi, 72, periodic=True),
            StateVar("theta_dot", "rad/s", -p.max_speed, p.max_speed, 65),
        )

    @property
    def actions(self) -> np.ndarray:
        t = self.params.max_torque
        return np.array([[-t], [0.0], [t]])

    def torque_term(self, action: int) -> float:
        """``3/(m l²)·u`` as Pendulum-v1 computes it: the torque arrives as float32, so the product is float32."""
        p = self.params
        return float(np.float32(3.0 / (p.m * p.l**2)) * np.float32(self.actions[int(action), 0]))

    def step(self, state, action: int, xp=np):
        p = self.params
        th, thdot = state[..., 0], state[..., 1]
        newthdot = thdot + (3 * p.g / (2 * p.l) * xp.sin(th) + self.torque_term(action)) * p.dt
        newthdot = xp.clip(newthdot, -p.max_speed, p.max_speed)
        newth = th + newthdot * p.dt
        return xp.stack([newth, newthdot], axis=-1)

    def step_exact(self, state, action: int) -> np.ndarray:
        """Gymnasium's ``PendulumEnv.step`` on one state: numpy float64 scalars, the torque as float32."""
        p = self.params
        th, thdot = np.asarray(state, dtype=np.float64)
        u = np.float32(self.actions[int(action), 0])
        newthdot = thdot + (3 * p.g / (2 * p.l) * np.sin(th) + 3.0 / (p.m * p.l**2) * u) * p.dt
        newthdot = np.clip(newthdot, -p.max_speed, p.max_speed)
        return np.array([th + newthdot * p.dt, newthdot], dtype=np.float64)

    def margin(self, state, xp=np):
        return self.params.theta_max - xp.abs(angle_normalize(state[..., 0], xp))


class PendulumLink(EnvLink):
    """Pendulum-v1 keeps its state in ``env.unwrapped.state`` (as the default link expects) and takes a torque
    ``Box(1,)``, which the default link fills from ``System.actions``; its observation is ``(cos θ, sin θ, θ̇)``,
    so learners and critics see the state ``(θ, θ̇)`` instead (the default rule for an observation of another
    layout). Only :meth:`set_state` differs: Pendulum-v1 also keeps the last torque, for rendering."""

    def set_state(self, env, state) -> np.ndarray:
        obs = super().set_state(env, state)
        env.unwrapped.last_u = None
        return obs


__all__ = ["Pendulum", "PendulumLink", "PendulumParams", "angle_normalize"]
