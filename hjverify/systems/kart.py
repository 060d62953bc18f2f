"""Reduced go-kart on a corner ("Kart3D corner"): kinematic bicycle with friction-limited curvature.

Provenance: the kinematic bicycle in path (Frenet) coordinates, e.g. Rajamani, *Vehicle Dynamics and Control*
(2012) §2.2 and the curvilinear models of Liniger et al. (2015); friction enters as a saturation of the path
curvature at ``a_lat / v²`` (lateral acceleration limit). Dimensions of a racing kart: wheelbase 1.01–1.07 m,
track width about 1.4 m. Built for hjverify as the racing system of the seed paper, reduced to three states so
that a grid ground truth is cheap.

## State

| index | name  | meaning                                           | unit  | default grid        |
|-------|-------|---------------------------------------------------|-------|---------------------|
| 0     | e_y   | lateral offset from the centre line (+ = inside)  | m     | [−3.8, 3.8], 77     |
| 1     | e_psi | heading error relative to the centre line         | rad   | [−1.2, 1.2], 49     |
| 2     | v     | speed (clipped to [v_min, v_max])                 | m/s   | [2, 16], 29         |

## Actions (15 = 5 steering angles × 3 longitudinal accelerations)

Index ``i = 3·j + k`` applies steering ``δ_j ∈ {−0.45, −0.225, 0, 0.225, 0.45}`` rad and acceleration
``a_k ∈ {−6, 0, +2.5}`` m/s² (brake, coast, throttle).

## Dynamics (continuous time, integrated with classical RK4 over ``dt``)

    κ_u = clip(tan(δ)/L, −a_lat/v², +a_lat/v²)      path curvature the tyres can hold
    ṡ   = v·cos(e_ψ) / (1 − κ·e_y)                  progress along the centre line
    ė_y = v·sin(e_ψ)
    ė_ψ = v·κ_u − κ·ṡ
    v̇   = a   (v held in [v_min, v_max])

κ = 1/R is the curvature of the corner (a left-hand bend). One function, :func:`kart_rk4`, steps both the grid
model and the Gymnasium environment ``hjverify/Kart-v0``, so they cannot drift apart.

## Margin (metres)

``g = min(w − |e_y|, w·(1 − |e_ψ|/ψ_max))`` with ``w = track_half_width − kart_half_width = 3.3 m`` and
``ψ_max = 1 rad``: off the track, or pointing more than a radian away from the track direction, is failure.

## Parameters

See :class:`KartParams`. Derived quantities (κ, the steady-state speed limit ``√(a_lat R)`` = 12 m/s at the
defaults, the margin width) are properties. Sensitivity: ``a_lat`` 9.81 (dry tyres, 1 g) to 14.7 m/s² (1.5 g).

## Environment ``hjverify/Kart-v0`` (:class:`KartEnv`, registered when :mod:`hjverify` is imported)

| | |
|---|---|
| Action space | ``Discrete(15)``: index ``3·j + k`` = steering ``δ_j`` × acceleration ``a_k`` |
| Observation | ``Box(3,)`` float32: ``(e_y [m], e_psi [rad], v [m/s])`` |
| Reward | progress along the centre line in this step, metres (``Δs``) |
| Termination | the margin ``g`` becomes negative (off the track or heading error > 1 rad); a start that has already failed (``g < 0`` at reset) ends the episode at its first step, without moving, so the environment agrees with the certificates' "failed at the start" |
| Truncation | ``max_episode_steps`` (default 300 steps = 30 s), applied by ``gymnasium.make`` |
| Start state | ``e_y ~ U(−0.5, 0.5)``, ``e_psi ~ U(−0.1, 0.1)``, ``v ~ U(4, 8)``; or ``reset(options={"state": s})`` |
| info | ``margin`` (g of the new state), ``progress`` (Δs); ``failed`` at reset; ``failed_at_start`` on the step that ends a failed start |

It steps with :func:`kart_rk4`, the integrator of the grid model, in float64::

    import gymnasium as gym, hjverify
    env = gym.make("hjverify/Kart-v0", render_mode="rgb_array")

## Version history

* v0 (hjverify 0.1): first version.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..errors import InputError
from .base import PlotSpec, StateVar, System

STEERING = (-0.45, -0.225, 0.0, 0.225, 0.45)  # rad
ACCELERATION = (-6.0, 0.0, 2.5)  # m/s²


@dataclass(frozen=True)
class KartParams:
    """Physical parameters of the reduced kart and its corner."""

    wheelbase: float = 1.05  #: m, L
    a_lat: float = 12.0  #: m/s², friction-limited lateral acceleration
    radius: float = 12.0  #: m, corner radius R (centre line)
    dt: float = 0.1  #: s, control period
    v_min: float = 2.0  #: m/s
    v_max: float = 16.0  #: m/s
    track_half_width: float = 4.0  #: m
    kart_half_width: float = 0.7  #: m
    psi_max: float = 1.0  #: rad, largest tolerated heading error

    @property
    def curvature(self) -> float:  # 1/m
        return 1.0 / self.radius

    @property
    def width(self) -> float:  # m, lateral room of the kart's centre
        return self.track_half_width - self.kart_half_width

    @property
    def steady_speed_limit(self) -> float:  # m/s, fastest steady cornering on the centre line
        return float(np.sqrt(self.a_lat * self.radius))


def _derivatives(e_y, e_psi, v, delta, accel, p: KartParams, xp):
    v_eff = xp.clip(v, p.v_min, p.v_max)
    k_lim = p.a_lat / v_eff**2
    kappa_u = xp.clip(np.tan(delta) / p.wheelbase, -k_lim, k_lim)
    s_dot = v_eff * xp.cos(e_psi) / (1.0 - p.curvature * e_y)
    ey_dot = v_eff * xp.sin(e_psi)
    epsi_dot = v_eff * kappa_u - p.curvature * s_dot
    # hold the speed at its bounds instead of integrating past them
    a = xp.where((v >= p.v_max) & (accel > 0), 0.0, xp.where((v <= p.v_min) & (accel < 0), 0.0, accel))
    return ey_dot, epsi_dot, a + 0.0 * v, s_dot


def kart_rk4(state, action: int, p: KartParams, xp=np):
    """One control period of the kart: ``(next_state [..., 3], progress Δs [...])`` by classical RK4.

    The single integrator shared by :class:`Kart` (the grid model) and ``hjverify/Kart-v0``.
    """
    j, k = divmod(int(action), len(ACCELERATION))
    delta, accel = STEERING[j], ACCELERATION[k]
    y0, q0, v0 = state[..., 0], state[..., 1], state[..., 2]
    h = p.dt
    k1 = _derivatives(y0, q0, v0, delta, accel, p, xp)
    k2 = _derivatives(y0 + 0.5 * h * k1[0], q0 + 0.5 * h * k1[1], v0 + 0.5 * h * k1[2], delta, accel, p, xp)
    k3 = _derivatives(y0 + 0.5 * h * k2[0], q0 + 0.5 * h * k2[1], v0 + 0.5 * h * k2[2], delta, accel, p, xp)
    k4 = _derivatives(y0 + h * k3[0], q0 + h * k3[1], v0 + h * k3[2], delta, accel, p, xp)

    def comb(i):
        return h / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])

    nxt = xp.stack([y0 + comb(0), q0 + comb(1), xp.clip(v0 + comb(2), p.v_min, p.v_max)], axis=-1)
    return nxt, comb(3)


class Kart(System):
    name = "kart"
    env_id = "hjverify/Kart-v0"
    env_entry_point = "hjverify.systems.kart:KartEnv"
    episode_steps = 300  # Kart-v0's time limit (30 s)
    plot = PlotSpec(axes=(0, 1), cuts={2: (4.0, 8.0, 12.0, 16.0)})
    verdict_slice = ((0, 1), {2: 8.0})  # e_y–e_ψ at 8 m/s
    nominal_policies = {"mpc racing": "hjverify.systems.kart_mpc:KartRacingMPC"}  # pushes the limits
    bench_grids = ((77, 49, 29), (153, 97, 57))  # the default grid and about twice the nodes per axis
    viability_cells = (76, 48, 28)  # one cell between neighbouring nodes of the default grid
    action_labels = tuple(
        f"steer {d:+.3f} rad, {'brake' if a < 0 else 'coast' if a == 0 else 'throttle'} {a:+.1f} m/s²"
        for d in STEERING
        for a in ACCELERATION
    )

    def __init__(self, params: KartParams | None = None):
        self.params = params or KartParams()
        p = self.params
        self.state_vars = (
            StateVar("e_y", "m", -3.8, 3.8, 77),
            StateVar("e_psi", "rad", -1.2, 1.2, 49),
            StateVar("v", "m/s", p.v_min, p.v_max, 29),
        )

    @property
    def actions(self) -> np.ndarray:
        return np.array([[d, a] for d in STEERING for a in ACCELERATION])

    def step(self, state, action: int, xp=np):
        return kart_rk4(state, action, self.params, xp)[0]

    def constraint_box(self):
        p = self.params
        return np.array([-p.width, -p.psi_max, -np.inf]), np.array([p.width, p.psi_max, np.inf])

    def margin(self, state, xp=np):
        p = self.params
        e_y, e_psi = state[..., 0], state[..., 1]
        return xp.minimum(p.width - xp.abs(e_y), p.width * (1.0 - xp.abs(e_psi) / p.psi_max))


# ---------------------------------------------------------------------------------------------------------
# The environment


class KartEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, params: KartParams | None = None):
        self.system = Kart(params)
        self.params = self.system.params
        p = self.params
        self.action_space = spaces.Discrete(self.system.n_actions)
        hi = np.array([2 * p.track_half_width, np.pi, p.v_max], dtype=np.float32)
        lo = np.array([-2 * p.track_half_width, -np.pi, p.v_min], dtype=np.float32)
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InputError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' or None")
        self.render_mode = render_mode
        self.state: np.ndarray | None = None
        self.s = 0.0  # arc length travelled, m (for rendering)

    def _obs(self):
        lo, hi = self.observation_space.low, self.observation_space.high
        return np.clip(self.state, lo, hi).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "state" in options:
            self.state = np.asarray(options["state"], dtype=np.float64).reshape(3).copy()
        else:
            self.state = np.array(
                [
                    self.np_random.uniform(-0.5, 0.5),
                    self.np_random.uniform(-0.1, 0.1),
                    self.np_random.uniform(4.0, 8.0),
                ]
            )
        self.s = 0.0
        g = float(self.system.margin(self.state))
        return self._obs(), {"margin": g, "failed": g < 0}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise InputError(f"action {action!r} is not in {self.action_space}")
        g0 = float(self.system.margin(self.state))
        if not g0 >= 0:  # a start that has already failed (off the track): the episode ends at its first step
            return self._obs(), 0.0, True, False, {"margin": g0, "progress": 0.0, "failed_at_start": True}
        nxt, ds = kart_rk4(self.state, int(action), self.params, np)
        self.state = np.asarray(nxt, dtype=np.float64)
        self.s += float(ds)
        g = float(self.system.margin(self.state))
        terminated = g < 0
        return self._obs(), float(ds), terminated, False, {"margin": g, "progress": float(ds)}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_kart(self.params, self.state, self.s)


def render_kart(p: KartParams, state, s: float, size: int = 400) -> np.ndarray:
    """Top view of the corner and the kart as an ``[size, size, 3]`` uint8 image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon, Wedge

    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    R, w = p.radius, p.track_half_width
    centre = np.array([0.0, R])  # left-hand bend around this point
    phi = s / R
    ax.add_patch(Wedge(centre, R + w, 0, 360, width=2 * w, color="0.35"))
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(centre[0] + R * np.sin(th), centre[1] - R * np.cos(th), "w--", lw=0.8)
    e_y, e_psi = float(state[0]), float(state[1])
    pos = centre + (R - e_y) * np.array([np.sin(phi), -np.cos(phi)])
    head = phi + e_psi
    fwd = np.array([np.cos(head), np.sin(head)])
    left = np.array([-fwd[1], fwd[0]])
    L, hw = 1.6, p.kart_half_width
    corners = [pos + fwd * L / 2 + left * hw, pos - fwd * L / 2 + left * hw,
               pos - fwd * L / 2 - left * hw, pos + fwd * L / 2 - left * hw]
    ax.add_patch(Polygon(corners, closed=True, color="tab:red"))
    ax.set_xlim(pos[0] - 12, pos[0] + 12)
    ax.set_ylim(pos[1] - 12, pos[1] + 12)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.text(0.02, 0.96, f"v = {float(state[2]):.1f} m/s", transform=ax.transAxes, color="k")
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
