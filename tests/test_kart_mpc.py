"""The kart's racing MPC (a nominal policy of the system's own): it races, maps to the nearest action, and runs
in the closed loop's rollouts beside the built-in nominal policies."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import hjverify  # noqa: F401  (registers hjverify/Kart-v0)
from hjverify import get_system
from hjverify.errors import InputError
from hjverify.evaluate.rollouts import nominal_policy, run_filtered
from hjverify.systems.kart import ACCELERATION, STEERING
from hjverify.systems.kart_mpc import KartRacingMPC


def test_the_mpc_races_on_the_track():
    """With 0.1 m of tightening it keeps a reset start on the track for 60 steps (6 s) and drives faster than it
    started, along the corner."""
    kart = get_system("kart")
    pol = KartRacingMPC(kart, tightening=0.1)
    env = gym.make("hjverify/Kart-v0")
    obs, _ = env.reset(seed=3)
    v0, progress = float(obs[2]), 0.0
    for _ in range(60):
        obs, r, term, trunc, info = env.step(int(pol(obs[None])[0]))
        progress += r
        assert not term and info["margin"] >= 0
    assert obs[2] > v0 and progress > 60 * 0.1 * v0


def test_the_first_control_maps_to_the_nearest_action():
    for j, d in enumerate(STEERING):
        for k, a in enumerate(ACCELERATION):
            assert KartRacingMPC.nearest_action(np.array([d + 0.01, a - 0.1])) == 3 * j + k
    assert KartRacingMPC.nearest_action(np.array([9.0, 9.0])) == 14  # beyond the levels: the outermost


def test_a_system_nominal_policy_in_the_rollouts_and_an_unknown_one_refused():
    kart = get_system("kart")
    critic = SimpleNamespace(system=kart, n_actions=kart.n_actions)
    starts = np.array([[0.0, 0.0, 6.0], [0.5, 0.05, 8.0]])
    returns: list = []
    failed, steps, overrides, total = run_filtered(kart, lambda obs: np.zeros((len(obs), 15)), -np.inf, starts,
                                                   "mpc racing", critic, 0, 20, returns)
    # no filter: nothing overridden; at the edge of the track (tightening 0) an episode may fail, and says so
    assert overrides == 0 and total == steps.sum() and len(returns) == 2 and min(returns) > 0
    assert all(f or n == 20 for f, n in zip(failed, steps))
    assert nominal_policy(kart, "mpc racing") is nominal_policy(kart, "mpc racing")  # built once
    with pytest.raises(InputError, match="not one of kart's"):
        nominal_policy(kart, "rally driver")
    with pytest.raises(InputError, match="not one of cartpole's"):
        nominal_policy(get_system("cartpole"), "mpc racing")
