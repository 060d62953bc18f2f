"""Gymnasium: hjverify's own environments, and the bridge between a system and its environment.

* :func:`make_env`, :func:`true_state`, :func:`set_state` — the environment of a system (``System.env_id``),
  its exact float64 state (observations are float32) and how to put it into a given state.
* ``hjverify/Kart-v0`` (:class:`KartEnv`), registered when :mod:`hjverify` is imported::

    import gymnasium as gym, hjverify
    env = gym.make("hjverify/Kart-v0", render_mode="rgb_array")

## Kart-v0

| | |
|---|---|
| Action space | ``Discrete(15)``: index ``3·j + k`` = steering ``δ_j`` × acceleration ``a_k`` (see ``hjverify.systems.kart``) |
| Observation | ``Box(3,)`` float32: ``(e_y [m], e_psi [rad], v [m/s])`` |
| Reward | progress along the centre line in this step, metres (``Δs``) |
| Termination | the margin ``g`` becomes negative (off the track or heading error > 1 rad) |
| Truncation | ``max_episode_steps`` (default 300 steps = 30 s), applied by ``gymnasium.make`` |
| Start state | ``e_y ~ U(−0.5, 0.5)``, ``e_psi ~ U(−0.1, 0.1)``, ``v ~ U(4, 8)``; or ``reset(options={"state": s})`` |
| info | ``margin`` (g of the new state), ``progress`` (Δs) |

Steps with :func:`hjverify.systems.kart.kart_rk4`, the integrator of the grid model, in float64.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import InputError
from .systems.kart import Kart, KartParams, kart_rk4


def make_env(system_name: str, max_episode_steps: int | None = None, render_mode=None):
    """``(env, system)``: ``gymnasium.make`` of the system's environment, with its default time limit or
    ``max_episode_steps``."""
    from .systems import get_system, trainable

    system = get_system(system_name)
    if system.env_id is None:
        raise InputError(f"system {system_name!r} has no environment; systems with one: {', '.join(trainable())}",
                         param="system")
    kw = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    return gym.make(system.env_id, render_mode=render_mode, **kw), system


def true_state(env) -> np.ndarray:
    """The environment's internal float64 state (observations are float32)."""
    return np.asarray(env.unwrapped.state, dtype=np.float64)


def set_state(env, state) -> np.ndarray:
    """Put a freshly reset environment into ``state``; returns the observation."""
    u = env.unwrapped
    u.state = np.asarray(state, dtype=np.float64).copy()
    if hasattr(u, "steps_beyond_terminated"):
        u.steps_beyond_terminated = None
    return np.asarray(u.state, dtype=np.float32)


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
        return self._obs(), {"margin": float(self.system.margin(self.state))}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise InputError(f"action {action!r} is not in {self.action_space}")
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


def register_envs() -> None:
    if Kart.env_id not in gym.registry:
        gym.register(id=Kart.env_id, entry_point="hjverify.envs:KartEnv", max_episode_steps=Kart.episode_steps)
