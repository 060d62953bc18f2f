"""Systems linked to environments of other packages, and periodic coordinates: Pendulum-v1 through its EnvLink
(bit-equal steps, witnesses replayed in Gymnasium's own environment and through a user's wrapper, the shield,
training), periodic interpolation and viability kernels, the Dubins car against the continuous-time answer, and
an audit that falls back to a finite horizon."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import hjverify
from hjverify import EPISODE, FOREVER, Grid, get_system
from hjverify.certify import SAFE, UNSAFE, certify_states, sample_states
from hjverify.certify.replay import step_rows, survived_in_env
from hjverify.certify.strategy import KernelInvariant
from hjverify.certify.viability import INVARIANT, NEVER, Cells, viability_kernel
from hjverify.solving.interpolation import interpolate
from hjverify.systems.env import env_link

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples" / "dubins_car"))
import hjverify_dubins  # noqa: E402, F401  (registers "dubins")

SHARE_GRIDS = True  # the systems' invariant sets and samples are computed once (conftest)


class DiscreteTorque(gym.ActionWrapper):
    """A user's wrapper: Pendulum-v1 driven by three action indices."""

    def __init__(self, env):
        super().__init__(env)
        self.action_space = gym.spaces.Discrete(3)

    def action(self, a):
        return np.array([(-2.0, 0.0, 2.0)[int(a)]], dtype=np.float32)


def test_pendulum_steps_like_gymnasium_bit_for_bit(rng):
    pd = get_system("pendulum")
    link = env_link(pd)
    env = link.make()
    mismatches = 0
    for ep in range(45):
        env.reset(seed=ep)
        s = link.state(env)
        for _ in range(200):
            a = int(rng.integers(3))
            exact, batched = pd.step_exact(s, a), pd.step(s[None], a)[0]
            link.step(env, a)
            s = link.state(env)
            mismatches += (not np.array_equal(exact, s)) + (not np.array_equal(batched, s))
    assert mismatches == 0  # 9000 transitions, both forms


def test_pendulum_witnesses_replay_in_gymnasium_and_through_a_wrapper():
    pd = get_system("pendulum")
    states = sample_states(pd, 200, seed=2)
    cert = certify_states(pd, states, 200)
    safe = np.flatnonzero(cert.verdict == SAFE)
    assert len(safe) > 5 and np.sum(cert.verdict == UNSAFE) > 100
    wrapped = DiscreteTorque(gym.make("Pendulum-v1", max_episode_steps=400))
    for i in safe[:15]:
        assert survived_in_env(pd, states[i], cert.witness_actions[i]) == 200
        assert survived_in_env(pd, states[i], cert.witness_actions[i], env=wrapped) == 200
    # a refutation withstands the exhaustive search of every action sequence up to its step
    checked = 0
    for i in np.flatnonzero((cert.verdict == UNSAFE) & (cert.refuted_by <= 8) & (cert.refuted_by > 0))[:20]:
        front = states[i][None]
        for _ in range(int(cert.refuted_by[i])):
            front = np.concatenate([pd.step(front, a) for a in range(3)])
            front = front[pd.margin(front) >= 0]
        assert len(front) == 0
        checked += 1
    assert checked > 5


def test_the_shield_holds_pendulum_and_passes_through_where_it_has_no_witness(rng):
    env = hjverify.SafetyShield(gym.make("Pendulum-v1"))  # the system is found by the environment's id
    assert env.system.name == "pendulum" and env.action_space == gym.spaces.Discrete(3)
    held = 0
    for start in ([0.05, 0.0], [-0.1, 0.3], [3.0, 0.0]):
        _, info = env.reset(seed=0, options={"state": np.array(start)})
        failures = 0
        for _ in range(200):
            _, _, term, trunc, info = env.step(int(rng.integers(3)))
            failures += info["shield"]["failed"]
            if trunc:
                break
        if info["shield"]["guaranteed"]:
            held += 1
            assert failures == 0
        else:
            assert "pass-through" in info["shield"]["mode"]
    assert held == 2


def test_training_runs_on_a_linked_environment():
    from hjverify.agent.config import TrainConfig
    from hjverify.learning.train import train

    res = train("pendulum", TrainConfig(episodes=2, learning_starts=20, batch_size=16, hidden=(16, 16),
                                        monitor_every=0, max_episode_steps=50))
    s = res.summary()
    assert s["episodes"] == 2 and s["env_steps"] > 0
    # an episode ends at the first failure (Pendulum-v1 never terminates on its own)
    for rec in res.log:
        assert rec["length"] == 50 or rec["failed"]


def test_periodic_interpolation_wraps_across_the_seam():
    g = Grid((0.0, -np.pi), (1.0, np.pi), (3, 8), (False, True))
    assert g.axes[1][-1] < np.pi and g.spacing[1] == pytest.approx(2 * np.pi / 8)
    v = np.cos(g.states()[..., 1]) + g.states()[..., 0]
    # the same data on an unrolled grid with node 0 repeated at +π (non-periodic)
    u = Grid((0.0, -np.pi), (1.0, np.pi), (3, 9))
    vu = np.concatenate([v, v[:, :1]], axis=1)
    pts = np.array([[0.3, np.pi - 1e-3], [0.7, -np.pi + 0.2], [0.5, 3.0], [0.1, -3.1]])
    assert np.allclose(interpolate(v, g, pts), interpolate(vu, u, pts), atol=1e-12)
    far = pts + np.array([0.0, 6 * np.pi])  # any number of turns away
    assert np.allclose(interpolate(v, g, far), interpolate(v, g, pts), atol=1e-9)
    assert np.all(np.isfinite(interpolate(v, g, far)))  # nothing is outside along a periodic axis


def test_periodic_viability_kernels_are_sound(rng):
    pd = get_system("pendulum")
    k = viability_kernel(pd, Cells.for_system(pd, pd.viability_cells))
    assert k.inner_converged and 0 < k.invariant_fraction < 0.1
    kept = np.argwhere(k.inner_level == INVARIANT)
    e = k.cells.edges
    idx = kept[rng.choice(len(kept), 60)]
    s = np.stack([rng.uniform(e[j][idx[:, j]], e[j][idx[:, j] + 1]) for j in range(2)], axis=-1)
    s[:, 0] += 2 * np.pi * rng.integers(-3, 4, len(s))  # the environment does not wrap its angle
    inv = KernelInvariant(k)
    for _ in range(1000):  # the recorded policy keeps every state in the kernel (and safe)
        assert np.all(inv.contains(s)) and np.all(pd.margin(s) >= 0)
        s = step_rows(pd, s, inv.action(s))
    removed = np.argwhere(k.outer_removed != NEVER)
    idx = removed[rng.choice(len(removed), 30)]
    for c in idx:  # every action sequence from a removed cell's centre fails within its removal step
        x = np.array([(e[j][c[j]] + e[j][c[j] + 1]) / 2 for j in range(2)])[None]
        x = x[pd.margin(x) >= 0]  # removed at step 0: failed already
        for _ in range(int(k.outer_removed[tuple(c)])):
            x = np.concatenate([pd.step(x, a) for a in range(3)])
            x = x[pd.margin(x) >= 0]
        assert len(x) == 0


def _dubins_continuous_safe(states, radius=1.0, dt=2e-3, t_max=8.0):
    """The continuous-time answer for the unbounded plane: turn as hard as possible one way until the car no longer
    approaches the disk, then go straight; safe iff for one of the two ways the distance never drops below R."""
    best = np.full(len(states), -np.inf)
    for turn in (-1.0, 1.0):
        x, y, h = (states[:, k].copy() for k in range(3))
        dmin = np.hypot(x, y)
        going = np.ones(len(states), bool)
        for _ in range(int(t_max / dt)):
            going &= x * np.cos(h) + y * np.sin(h) < 0
            if not going.any():
                break
            x = np.where(going, x + dt * np.cos(h), x)
            y = np.where(going, y + dt * np.sin(h), y)
            h = np.where(going, h + dt * turn, h)
            dmin = np.minimum(dmin, np.hypot(x, y))
        best = np.maximum(best, dmin)
    return best >= radius


@pytest.fixture(scope="module")
def dubins_cache(tmp_path_factory):
    """One cache for the Dubins tests: the default grid's undiscounted value and the viability kernel, once."""
    return hjverify.DiskCache(tmp_path_factory.mktemp("dubins"))


def test_the_dubins_car_against_the_continuous_time_answer(rng, dubins_cache):
    dubins = get_system("dubins")
    sol = dubins_cache.solution(dubins, Grid.for_system(dubins), hjverify.SolverSettings(gamma=1.0))
    assert sol.success  # the default 81x81x48 grid, heading periodic
    pts = rng.uniform([-2.5, -2.5, -np.pi], [2.5, 2.5, np.pi], size=(4000, 3))  # far from the box's edges
    pts = pts[dubins.margin(pts) >= 0]
    ref, grid = _dubins_continuous_safe(pts), sol.value_at(pts) > 0
    unsafe_iou = np.sum(~ref & ~grid) / np.sum(~ref | ~grid)
    assert np.mean(ref == grid) > 0.98 and unsafe_iou > 0.7
    # the avoid set turns with the heading: heading at the disk is unsafe closer in than heading away
    ahead, away = np.array([[-1.3, 0.0, 0.0]]), np.array([[-1.3, 0.0, np.pi]])
    assert sol.value_at(ahead)[0] < 0 < sol.value_at(away)[0]


def test_dubins_certificates_for_ever_and_the_audit_without_an_episode(dubins_cache):
    from hjverify.evaluate.audit import AuditSettings, audit_horizon, run_audit
    from hjverify.evaluate.critics import grid_critic

    dubins = get_system("dubins")
    cache = dubins_cache
    states = sample_states(dubins, 200, seed=3)
    cert = certify_states(dubins, states, FOREVER, resources=cache)
    assert cert.counts()["undecided"] <= 10 and np.sum(cert.verdict == SAFE) > 150
    assert audit_horizon(dubins, EPISODE, cache)[0] is FOREVER  # its viability kernel gives an invariant set
    critic = grid_critic(cache.solution(dubins, Grid.for_system(dubins, (21, 21, 16)),
                                        hjverify.SolverSettings(gamma=0.9)))
    rep = run_audit(critic, AuditSettings(samples=150, rollouts=0, slice_points=0),
                    grid=Grid.for_system(dubins, (21, 21, 16)), cache=cache)
    assert rep.closed_loop is None and rep.certified["horizon"] is None and rep.certified["n"] == 150
