"""The shield: zero failures from certified starts with a uniformly random nominal policy."""

import gymnasium as gym
import numpy as np
import pytest

import hjverify  # noqa: F401
from hjverify import InputError
from hjverify.evaluate.shield import SafetyShield


def _run(env, episodes, rng, start=None):
    failures = overrides = steps = guaranteed = 0
    for ep in range(episodes):
        obs, info = env.reset(seed=ep, options=None if start is None else {"state": start})
        guaranteed += info["shield"]["guaranteed"]
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
            steps += 1
            overrides += info["shield"]["overridden"]
            failures += bool(term)
            done = term or trunc
    return failures, guaranteed, overrides / steps


def test_cartpole_shield_never_fails_with_a_random_nominal_policy():
    env = SafetyShield(gym.make("CartPole-v1"))
    failures, guaranteed, rate = _run(env, 12, np.random.default_rng(0))
    assert guaranteed == 12 and failures == 0 and 0 < rate < 0.5


def test_kart_shield_never_fails_with_a_random_nominal_policy():
    env = SafetyShield(gym.make("hjverify/Kart-v0", max_episode_steps=150))
    assert env.horizon == 150
    failures, guaranteed, rate = _run(env, 4, np.random.default_rng(1))
    assert guaranteed == 4 and failures == 0


def test_without_a_witness_the_shield_passes_actions_through_and_says_so():
    env = SafetyShield(gym.make("hjverify/Kart-v0"))
    obs, info = env.reset(seed=0, options={"state": [3.2, 0.9, 16.0]})  # inside, pointing out, top speed: doomed
    assert not info["shield"]["guaranteed"] and "pass-through" in info["shield"]["mode"]
    _, _, _, _, info = env.step(4)
    assert not info["shield"]["overridden"]


def test_a_reset_outside_the_grid_passes_actions_through():
    env = SafetyShield(gym.make("hjverify/Kart-v0"))
    _, info = env.reset(seed=0, options={"state": [3.95, 0.0, 8.0]})  # beyond the grid's e_y box: failed already
    assert not info["shield"]["guaranteed"] and "pass-through" in info["shield"]["mode"]
    _, _, _, _, info = env.step(7)
    assert info["shield"]["action"] == 7 and not info["shield"]["overridden"]


def test_shield_refuses_other_environments():
    with pytest.raises(InputError, match="SafetyShield .* pass system"):
        SafetyShield(gym.make("MountainCar-v0"))


@pytest.mark.slow
def test_cartpole_shield_thousand_episodes():
    """README's figure: 1000 episodes of 500 steps, uniformly random nominal actions, no failure."""
    env = SafetyShield(gym.make("CartPole-v1"))
    failures, guaranteed, _ = _run(env, 1000, np.random.default_rng(7))
    assert guaranteed == 1000 and failures == 0
