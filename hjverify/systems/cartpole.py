"""CartPole-v1, exactly as Gymnasium steps it.

Provenance: ``gymnasium.envs.classic_control.cartpole.CartPoleEnv.step`` (Gymnasium 1.x, Euler integrator),
after Barto, Sutton & Anderson (1983) and Florian (2005), "Correct equations for the dynamics of the cart-pole
system". The safety margin is the seed paper's (§6.3).

## State

| index | name      | meaning                      | unit  | default grid          |
|-------|-----------|------------------------------|-------|-----------------------|
| 0     | x         | cart position                | m     | [−2.4, 2.4], 31 nodes       |
| 1     | x_dot     | cart velocity                | m/s   | [−4, 4], 31 nodes           |
| 2     | theta     | pole angle (0 = upright)     | rad   | [−0.2094, 0.2094], 41 nodes |
| 3     | theta_dot | pole angular velocity        | rad/s | [−4, 4], 41 nodes           |

Velocities are unbounded in the real system; the grid box is a modelling choice (see ``hjverify.grid`` for the
rule applied to successors that leave it, and ``Solution.box_exit_fraction`` for how much it matters). The grid
box in x and θ is exactly the constraint set, so every failing successor leaves the box and takes the value
``g(s')`` of the failed state, which is Gymnasium's termination. The angle axes get more nodes because the pole
moves several θ-cells per step while the cart moves a fraction of an x-cell.

## Actions

| index | meaning             | force on the cart |
|-------|---------------------|-------------------|
| 0     | push cart to left   | −10 N             |
| 1     | push cart to right  | +10 N             |

## Dynamics (explicit Euler, τ = 0.02 s; x and θ advance with the *old* velocities)

    temp = (F + m_p·l·θ̇²·sinθ) / (m_c + m_p)
    θ̈ = (g·sinθ − cosθ·temp) / (l·(4/3 − m_p·cos²θ / (m_c + m_p)))
    ẍ = temp − m_p·l·θ̈·cosθ / (m_c + m_p)
    x ← x + τẋ;  ẋ ← ẋ + τẍ;  θ ← θ + τθ̇;  θ̇ ← θ̇ + τθ̈

## Margin and episode end

``g = min(2.4 − |x|, (θ_max − |θ|)/5)`` (metres; the angle term scaled by 1/5 as in the seed paper), with
``θ_max = 12·2π/360`` computed as Gymnasium computes it (``np.deg2rad(12)`` is one ulp larger). Gymnasium
terminates when |x| > 2.4 or |θ| > θ_max, i.e. exactly when ``g < 0``; truncation at 500 steps is not a failure.

## Parameters

See :class:`CartPoleParams`. Derived quantities (total mass, m_p·l) are properties, never stored, so they cannot
drift from the masses (Gymnasium's phys2d JAX twin stores ``polemass_length = masspole + length``, which is wrong).

## Version history

* v1 (hjverify 0.1): first version, matches Gymnasium CartPole-v1 ``kinematics_integrator="euler"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .base import PlotSpec, StateVar, System


@dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters of Gymnasium's CartPole-v1."""

    gravity: float = 9.8  #: m/s²
    masscart: float = 1.0  #: kg
    masspole: float = 0.1  #: kg
    length: float = 0.5  #: m, half the pole length
    force_mag: float = 10.0  #: N, magnitude of the push
    tau: float = 0.02  #: s, time step
    x_threshold: float = 2.4  #: m, |x| beyond this is failure
    theta_threshold_deg: float = 12.0  #: deg, |θ| beyond this is failure
    angle_weight: float = 5.0  #: the margin divides the angle term by this (seed paper §6.3)

    @property
    def total_mass(self) -> float:  # kg
        return self.masspole + self.masscart

    @property
    def polemass_length(self) -> float:  # kg·m
        return self.masspole * self.length

    @property
    def theta_threshold(self) -> float:  # rad, computed as Gymnasium does (12·2π/360, not deg2rad(12))
        return self.theta_threshold_deg * 2 * math.pi / 360


class CartPole(System):
    name = "cartpole"
    action_labels = ("push left", "push right")
    env_id = "CartPole-v1"
    episode_steps = 500  # Gymnasium's time limit
    undiscounted_horizon = 500  # the interpolating undiscounted iteration leaks value without end (README)
    preferred_kernel = "separable"
    plot = PlotSpec(axes=(0, 2), cuts={1: (-1.0, 0.0, 1.0), 3: (-1.0, 0.0, 1.0)})
    verdict_slice = ((2, 3), {0: 0.0, 1: 0.0})  # θ–θ̇ at x = ẋ = 0, the picture people know
    bench_grids = ((31, 31, 31, 31), (41, 41, 41, 41), (51, 51, 51, 51))
    certifier = "hjverify.certify.cartpole:CartPoleStrategy"

    def __init__(self, params: CartPoleParams | None = None):
        self.params = params or CartPoleParams()
        p = self.params
        th = p.theta_threshold
        self.state_vars = (
            StateVar("x", "m", -p.x_threshold, p.x_threshold, 31),
            StateVar("x_dot", "m/s", -4.0, 4.0, 31),
            StateVar("theta", "rad", -th, th, 41),
            StateVar("theta_dot", "rad/s", -4.0, 4.0, 41),
        )

    @property
    def actions(self) -> np.ndarray:
        return np.array([[-self.params.force_mag], [self.params.force_mag]])

    def step(self, state, action: int, xp=np):
        p = self.params
        x, x_dot, theta, theta_dot = (state[..., i] for i in range(4))
        force = p.force_mag if int(action) == 1 else -p.force_mag
        costheta = xp.cos(theta)
        sintheta = xp.sin(theta)
        temp = (force + p.polemass_length * theta_dot**2 * sintheta) / p.total_mass
        thetaacc = (p.gravity * sintheta - costheta * temp) / (
            p.length * (4.0 / 3.0 - p.masspole * costheta**2 / p.total_mass)
        )
        xacc = temp - p.polemass_length * thetaacc * costheta / p.total_mass
        return xp.stack(
            [
                x + p.tau * x_dot,
                x_dot + p.tau * xacc,
                theta + p.tau * theta_dot,
                theta_dot + p.tau * thetaacc,
            ],
            axis=-1,
        )

    def step_exact(self, state, action: int) -> np.ndarray:
        """Gymnasium's ``CartPoleEnv.step`` line by line: numpy float64 scalars, ``np.cos``, ``np.square``."""
        p = self.params
        x, x_dot, theta, theta_dot = np.asarray(state, dtype=np.float64)
        force = p.force_mag if action == 1 else -p.force_mag
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + p.polemass_length * np.square(theta_dot) * sintheta) / p.total_mass
        thetaacc = (p.gravity * sintheta - costheta * temp) / (
            p.length * (4.0 / 3.0 - p.masspole * np.square(costheta) / p.total_mass)
        )
        xacc = temp - p.polemass_length * thetaacc * costheta / p.total_mass
        return np.array((x + p.tau * x_dot, x_dot + p.tau * xacc, theta + p.tau * theta_dot,
                         theta_dot + p.tau * thetaacc), dtype=np.float64)

    def sample_box(self):
        """The constraint set with velocities within ±3 (m/s, rad/s): the states an episode meets, where the grid's
        velocity box (±4) does not cut the safe set."""
        p = self.params
        return (np.array([-p.x_threshold, -3.0, -p.theta_threshold, -3.0]),
                np.array([p.x_threshold, 3.0, p.theta_threshold, 3.0]))

    def constraint_box(self):
        p = self.params
        return (np.array([-p.x_threshold, -np.inf, -p.theta_threshold, -np.inf]),
                np.array([p.x_threshold, np.inf, p.theta_threshold, np.inf]))

    def margin(self, state, xp=np):
        p = self.params
        x, theta = state[..., 0], state[..., 2]
        return xp.minimum(p.x_threshold - xp.abs(x), (p.theta_threshold - xp.abs(theta)) / p.angle_weight)

