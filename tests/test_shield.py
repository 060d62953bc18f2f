"""The shield: zero failures from certified starts with a uniformly random nominal policy."""

import gymnasium as gym
import numpy as np
import pytest

import hjverify  # noqa: F401
from hjverify import InputError
from hjverify.evaluate.shield import SafetyShield

SHARE_GRIDS = True  # every test builds the same shields: their invariant sets are computed once (conftest)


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


# ---------------------------------------------------------------------------------------------------------
# The guarantee is exactly true at every step


def test_non_finite_starts_are_refused():
    env = SafetyShield(gym.make("CartPole-v1"))
    with pytest.raises(InputError, match="not finite"):
        env.reset(seed=0, options={"state": [0.0, np.nan, 0.0, 0.0]})

    class NanReset(gym.Wrapper):
        def reset(self, **kw):
            obs, info = self.env.reset(**kw)
            self.env.unwrapped.state = np.array([np.nan, 0.0, 0.0, 0.0])
            return obs, info

    env = SafetyShield(NanReset(gym.make("CartPole-v1")), system="cartpole")
    with pytest.raises(InputError, match="non-finite"):
        env.reset(seed=0)


@pytest.mark.filterwarnings("ignore:.*not within the observation space")
def test_failed_and_out_of_domain_starts_pass_through():
    env = SafetyShield(gym.make("CartPole-v1"))
    for start in ([0.0, 0.0, 0.5, 0.0], [3.0, 0.0, 0.0, 0.0], [0.0, 50.0, 0.0, 0.0]):  # failed; outside
        _, info = env.reset(seed=0, options={"state": start})
        assert not info["shield"]["guaranteed"] and "pass-through" in info["shield"]["mode"], start
        _, _, _, _, info = env.step(1)
        assert info["shield"]["action"] == 1 and not info["shield"]["guaranteed"]


def test_without_a_time_limit_the_invariant_set_keeps_the_guarantee():
    """2,000 steps of CartPole with no time limit: the guarantee holds past 500 steps, with no failure."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    env = SafetyShield(CartPoleEnv(), system="cartpole")
    assert env.horizon is None
    rng = np.random.default_rng(3)
    _, info = env.reset(seed=1)
    assert info["shield"]["guaranteed"] and info["shield"]["remaining"] is None
    for t in range(2000):
        _, _, term, _, info = env.step(int(rng.integers(2)))
        assert info["shield"]["guaranteed"] and not term and not info["shield"]["failed"], t
    assert 0 < env.overrides < 2000


def test_past_the_episode_the_guarantee_is_what_the_invariant_set_gives():
    env = SafetyShield(gym.make("CartPole-v1", max_episode_steps=40))
    rng = np.random.default_rng(5)
    _, info = env.reset(seed=2)
    assert info["shield"]["guaranteed"]
    for _ in range(120):  # stepping on after the time limit truncated the episode
        _, _, term, _, info = env.step(int(rng.integers(2)))
        sh = info["shield"]
        if sh["remaining"] < 0 and sh["guaranteed"]:  # at 0 the episode has just ended, held
            assert env.invariant.contains_one(env.link.state(env.env))  # past it only the invariant set vouches
        assert not (sh["guaranteed"] and term)
        if term:
            break


class Sticky(gym.ActionWrapper):
    """With probability 1/2 the previous action is repeated."""

    def __init__(self, env):
        super().__init__(env)
        self.prev, self.rng = 0, np.random.default_rng(0)

    def action(self, a):
        self.prev = self.prev if self.rng.random() < 0.5 else a
        return self.prev


class Flipped(gym.ActionWrapper):
    def action(self, a):
        return 1 - a


class Heavier(gym.Wrapper):
    def reset(self, **kw):
        self.env.unwrapped.gravity = 12.0
        return self.env.reset(**kw)


@pytest.mark.parametrize("wrapper", [Sticky, Flipped, Heavier], ids=["sticky", "flipped", "heavier"])
def test_wrappers_that_change_the_dynamics_drop_the_guarantee_loudly(wrapper):
    from hjverify.evaluate.shield import ShieldMismatchWarning

    env = SafetyShield(wrapper(gym.make("CartPole-v1")), system="cartpole")
    _, info = env.reset(seed=0)
    assert info["shield"]["guaranteed"]
    rng = np.random.default_rng(0)
    with pytest.warns(ShieldMismatchWarning, match="guarantee is dropped"):
        for _ in range(60):
            _, _, term, trunc, info = env.step(int(rng.integers(2)))
            if info["shield"]["mismatch"] or term or trunc:
                break
    sh = info["shield"]
    assert sh["mismatch"] and not sh["guaranteed"] and "dynamics differ" in sh["mode"]
    _, _, _, _, info = env.step(0)
    assert not info["shield"]["guaranteed"] and info["shield"]["action"] == 0  # passed through from then on


def test_cartpoles_compiled_plans_are_the_python_plans_bit_for_bit():
    from hjverify.certify import sample_states, strategy_for
    from hjverify.certify.cartpole import compiled_step_matches
    from hjverify.certify.strategy import Strategy
    from hjverify.systems import get_system

    system = get_system("cartpole")
    strategy = strategy_for(system)
    assert compiled_step_matches(system, n=512) and strategy._compiled() is not None
    states = np.concatenate([sample_states(system, 150, seed=4), [[0.0, 0.0, 0.0, 0.0], [2.5, 0, 0, 0]]])
    found = 0
    for s in states:
        for steps in (500, 37, 0, None):
            fast, slow = strategy.backup_plan(s, steps), Strategy.backup_plan(strategy, s, steps)
            assert fast == slow, (s, steps)
            found += fast is not None and len(fast) > 0
            if fast:
                assert strategy.plan_survives(s, fast) == Strategy.plan_survives(strategy, s, fast) == len(fast)
                bad = list(fast)
                bad[-1] = 1 - bad[-1]
                assert strategy.plan_survives(s, bad) == Strategy.plan_survives(strategy, s, bad)
    assert found > 50  # plans of every kind were compared, not only None


def test_an_offered_witness_is_held_only_when_its_replay_survives():
    from hjverify.certify import certify_states, sample_states
    from hjverify.systems import get_system

    system = get_system("cartpole")
    env = SafetyShield(gym.make("CartPole-v1", max_episode_steps=80))
    cert = certify_states(system, sample_states(system, 60, seed=9), 80)
    i = int(np.flatnonzero(cert.verdict == 1)[0])
    s, w = cert.states[i], cert.witness_actions[i]
    env._backup_plan = lambda *a: None  # only the offered witness (or the search) can give one
    env._search = lambda *a: None
    assert env.reset(options={"state": s, "witness": w})[1]["shield"]["guaranteed"]
    assert env._plan == [int(a) for a in w]
    dead = np.flatnonzero(cert.verdict == -1)
    j = int(dead[np.argmax(cert.refuted_by[dead])])  # a start that fails however it is driven
    assert not env.reset(options={"state": cert.states[j], "witness": w})[1]["shield"]["guaranteed"]
    assert not env.reset(options={"state": s, "witness": w[:40]})[1]["shield"]["guaranteed"]  # too short


def test_a_compiled_step_that_disagrees_with_the_environment_switches_the_fast_plans_off():
    from hjverify.certify import strategy_for
    from hjverify.systems import get_system

    system = get_system("cartpole")
    strategy = strategy_for(system)
    s = np.array([0.1, -0.2, 0.03, 0.1])
    exact = system.step_exact(s, 1)
    assert strategy.confirm_step(s, 1, exact) and strategy._compiled() is not None
    with pytest.warns(RuntimeWarning, match="compiled step differed"):
        assert not strategy.confirm_step(s, 1, np.nextafter(exact, np.inf))
    assert strategy._compiled() is None  # from now on the Python plans
    assert strategy.backup_plan(s, 50) is not None


def test_an_offered_witness_must_be_action_indices():
    env = SafetyShield(gym.make("CartPole-v1", max_episode_steps=5))
    for bad in ([0, 1, 2, 0, 1], [0.5, 1, 0, 0, 1], [np.nan] * 5, ["a"] * 5):
        with pytest.raises(InputError, match="action indices"):
            env._offered_witness(bad)
    assert env._offered_witness(np.array([0.0, 1.0])) == [0, 1]
