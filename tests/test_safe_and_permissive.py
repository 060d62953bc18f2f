"""Exploring and counterexample-guided episode starts (hjverify.learning.starts), and the experiment's targets of
a safe and permissive filter."""

from __future__ import annotations

from fractions import Fraction
from types import SimpleNamespace

import numpy as np
import pytest

from hjverify.agent.config import RECIPES, TrainConfig
from hjverify.certify import SAFE, UNDECIDED, UNSAFE
from hjverify.errors import InputError
from hjverify.learning.experiment import TARGETS, analyse
from hjverify.learning.starts import Starts
from hjverify.learning.train import train
from hjverify.systems import get_system
from hjverify.systems.env import env_link

SHARE_GRIDS = True  # the runs here certify the same monitor samples (conftest)


@pytest.mark.parametrize("ratio", [0.0, 0.25, 0.5, 1.0, 0.3, 4.0, 0.29, 0.58, 2.3])
def test_the_plan_adds_the_exploring_episodes_it_is_given_between_the_training_episodes(ratio):
    system = get_system("cartpole")
    cfg = TrainConfig(episodes=200, explore_starts=ratio)
    plan = Starts(system, env_link(system), cfg).plan()
    training = [e for e, exploring in plan if not exploring]
    assert training == list(range(200))  # every training episode, in order, whatever the ratio
    for n in range(1, 201):  # after n training episodes: floor(n r) exploring ones, each after its episode
        upto = plan[: plan.index((n - 1, False)) + 1]
        after = [p for p in plan[plan.index((n - 1, False)) + 1:] if p[0] == n - 1]
        assert sum(x for _, x in upto + after) == int(n * Fraction(str(ratio)))  # exact: 100 × 0.29 is 29
        assert all(p == (n - 1, True) for p in after)


def test_a_box_start_puts_the_environment_in_a_state_inside_the_constraints():
    system = get_system("cartpole")
    link = env_link(system)
    s = Starts(system, link, TrainConfig(explore_starts=1.0))
    low, high = system.sample_box()
    env = link.make()
    for ep in range(20):
        obs, _ = env.reset(seed=ep)
        obs, kind = s.begin(env, True, obs)
        state = link.state(env)
        assert kind == "box" and system.margin(state) >= 0 and np.all(state >= low) and np.all(state <= high)
        assert np.array_equal(obs, state.astype(np.float32))
        assert not np.all(np.abs(state) <= 0.05)  # not the reset distribution (every coordinate within ±0.05)
        s2 = env.step(0)[0]  # the environment steps on from there: Gymnasium's own step of that state
        assert np.allclose(s2, system.step(state, 0), atol=1e-6)
    env.close()


def test_counterexamples_are_exactly_the_monitor_states_the_critic_got_wrong():
    system = get_system("cartpole")
    s = Starts(system, env_link(system), TrainConfig(explore_starts=0.5, explore_from="counterexamples",
                                                     monitor_every=5))
    states = np.arange(24, dtype=float).reshape(6, 4)
    cert = SimpleNamespace(states=states, verdict=np.array([SAFE, SAFE, UNSAFE, UNSAFE, UNDECIDED, UNDECIDED]))
    q = np.array([0.5, -0.5, 0.5, -0.5, 0.5, -0.5])  # called safe at threshold 0: rows 0, 2, 4
    s.learn(q, cert, 0.0)
    assert np.array_equal(s.pool, states[[1, 2]])  # certified safe called unsafe, certified unsafe called safe
    s.learn(q, cert, 1.0)  # nothing is called safe now: every certified-safe state is wrong
    assert np.array_equal(s.pool, states[[0, 1]])
    link = env_link(system)
    env = link.make()
    env.reset(seed=0)
    assert s.begin(env, False, "obs") == ("obs", "reset")
    obs, kind = s.begin(env, True, None)
    assert kind == "counterexample" and any(np.array_equal(link.state(env), r) for r in states[[0, 1]])


def test_exploring_starts_are_checked():
    with pytest.raises(InputError, match="explore_starts"):
        TrainConfig(explore_starts=-0.5)
    with pytest.raises(InputError, match="explore_starts"):
        TrainConfig(filter="shield", explore_starts=0.5)
    with pytest.raises(InputError, match="monitor_every"):
        TrainConfig(explore_starts=0.5, explore_from="counterexamples")
    with pytest.raises(InputError, match="explore_from"):
        TrainConfig(explore_from="anywhere")
    assert TrainConfig(**RECIPES["guided"]).explore_from == "counterexamples"


def test_a_run_with_exploring_starts_logs_them_and_reports_its_reset_episodes_apart():
    cfg = TrainConfig(episodes=3, explore_starts=1.0, learning_starts=20, batch_size=16, max_episode_steps=60)
    res = train("cartpole", cfg)
    assert [(r["episode"], r["start"]) for r in res.log] == [(0, "reset"), (0, "box"), (1, "reset"), (1, "box"),
                                                             (2, "reset"), (2, "box")]
    s = res.summary()
    reset = [r for r in res.log if r["start"] == "reset"]
    assert s["mean_return"] == pytest.approx(np.mean([r["return"] for r in reset]))
    assert s["episodes"] == 3 and s["exploring_episodes"] == 3
    assert s["failures"] == sum(r["failed"] for r in reset)
    assert s["shield_rate"] == pytest.approx(sum(r["overrides"] for r in reset) / sum(r["length"] for r in reset))
    assert s["exploring_failures"] == sum(r["failed"] for r in res.log if r["start"] == "box")


def test_the_compiled_trainer_takes_the_same_starts():
    from hjverify.learning.jax_train import train_seeds

    cfg = TrainConfig(episodes=2, explore_starts=1.5, learning_starts=20, batch_size=16, max_episode_steps=40,
                      updates="jax")
    res = train_seeds("cartpole", [cfg], mapping="loop", trace=True)[0]
    assert [(r["episode"], r["start"]) for r in res.log] == [(0, "reset"), (0, "box"), (1, "reset"), (1, "box"),
                                                             (1, "box")]
    ref = Starts(get_system("cartpole"), env_link("cartpole"), cfg)  # the same stream: the same box states
    for r in res.log:
        if r["start"] == "box":
            first = r["trace"]["obs"][0]
            assert np.array_equal(first, ref._box_state().astype(np.float32))


def _fake_experiment(cl_cert, grid_cert, fs_upper, fu_upper, over, shield_over=20.0):
    """An experiment record with chosen per-seed figures (2 seeds, 2 episodes) for :func:`analyse`."""
    def run(name, seed, filt, cl, fsu, fuu, ov):
        log = [{"return": 10.0, "failed": False, "shield_rate": ov / 100, "start": "reset"}] * 2
        rate = {"lower": 0.0, "upper": fsu / 100}
        ev = {"false_safe": rate, "false_unsafe": {"lower": 0.0, "upper": fuu / 100}, "threshold": 0.0,
              "closed_loop": {"reset": 0.0, "certified safe": cl / 100},
              "override_rate": {"reset": ov / 100, "certified safe": ov / 100}}
        return {"name": name, "config": {"filter": filt, "seed": seed}, "log": log, "evaluation": ev,
                "summary": {"steps_per_second": 1.0, "monitor": []}}

    runs = [run("guided", i, "lrsf", cl_cert[i], fs_upper[i], fu_upper[i], over[i]) for i in range(2)]
    runs += [run("shield", i, "shield", 0.0, 50.0, 0.0, shield_over) for i in range(2)]
    gb = {"guided": {"gamma": 0.999, "solution": {}, "reset": [0.0, 0.0],
                     "certified safe": [g / 100 for g in grid_cert]}}
    return {"system": "cartpole", "seeds": 2, "episodes": 2, "rollouts": 1, "eval_samples": 1,
            "configs": ["guided", "shield"], "runs": runs, "grid_baseline": gb}


def test_the_targets_are_the_means_over_seeds_and_judged_by_their_intervals():
    exp = _fake_experiment(cl_cert=[20.0, 28.0], grid_cert=[17.0, 21.0], fs_upper=[0.5, 0.9],
                           fu_upper=[20.0, 40.0], over=[25.0, 35.0])
    t = analyse(exp)["targets"]["guided"]
    assert set(t) == {k for k, *_ in TARGETS}
    assert t["grid_gap"]["mean"] == pytest.approx(5.0)  # (3 + 7) / 2: the gap is taken seed by seed
    assert t["override_ratio"]["mean"] == pytest.approx(1.5)  # 30 % over the shield's 20 %
    assert t["override_ratio"]["met_mean"] and not t["override_ratio"]["met_interval"]  # 35 / 20 at one seed
    assert t["false_safe_upper"]["met_interval"] and t["false_safe_upper"]["hi"] == pytest.approx(0.9)
    assert t["false_unsafe_upper"]["mean"] == pytest.approx(30.0) and t["false_unsafe_upper"]["met_mean"]
    assert not t["false_unsafe_upper"]["met_interval"]  # the interval reaches 40 %
    assert not t["grid_gap"]["met_interval"] and t["grid_gap"]["hi"] == pytest.approx(7.0)  # seed by seed: 3, 7
    del exp["grid_baseline"]  # without the grid's closed loop the other targets are still judged
    assert set(analyse(exp)["targets"]["guided"]) == {"false_safe_upper", "false_unsafe_upper", "override_ratio"}


def test_counterexample_guided_runs_start_from_the_monitors_counterexamples_once_there_are_some():
    cfg = TrainConfig(episodes=4, explore_starts=1.0, explore_from="counterexamples", monitor_every=1,
                      monitor_samples=200, learning_starts=20, batch_size=16, max_episode_steps=40)
    res = train("cartpole", cfg)
    starts = [r["start"] for r in res.log]
    assert starts[:2] == ["reset", "counterexample"]  # the first monitor point (after episode 0) found some
    assert set(starts[1::2]) == {"counterexample"} and set(starts[0::2]) == {"reset"}
    assert [r["episode"] for r in res.log if "monitor" in r] == [0, 1, 2, 3]  # training episodes only


def test_the_experiment_reports_a_nominal_policy_of_the_systems_own_and_refuses_others():
    from hjverify.learning.experiment import _markdown, run_experiment
    from hjverify.learning.settings import ExperimentSettings

    with pytest.raises(InputError, match="cartpole's own: it has none"):
        run_experiment("cartpole", ExperimentSettings(nominal="mpc racing", configs=("sac",)))
    with pytest.raises(InputError, match="always runs the uniformly random"):
        run_experiment("kart", ExperimentSettings(nominal="uniform random", configs=("sac",)))
    exp = _fake_experiment(cl_cert=[20.0, 24.0], grid_cert=[17.0, 17.0], fs_upper=[0.5, 0.9],
                           fu_upper=[20.0, 40.0], over=[25.0, 35.0])
    for i, r in enumerate(exp["runs"]):
        r["evaluation"]["nominal"] = {"policy": "mpc racing", "episodes": 3, "failures": i / 4,
                                      "override_rate": 0.1, "mean_return": 300.0 + i}
    a = analyse(exp)
    assert a["nominal"] == {"policy": "mpc racing", "episodes": 3}
    assert a["agents"]["guided"]["nominal_failures"]["per_seed"] == [0.0, 25.0]
    assert a["agents"]["shield"]["nominal_return"]["mean"] == pytest.approx(302.5)
    text = _markdown(a, "hjverify experiment kart")
    assert "closed loop, nominal mpc racing, failures from reset (%) | 12.5" in text


def test_the_tradeoff_is_the_first_threshold_that_meets_the_false_safe_bound():
    from hjverify.learning.experiment import tradeoff

    verdict = np.array([UNSAFE] * 100 + [SAFE] * 100)
    q = np.concatenate([np.linspace(-1, 0.2, 100), np.linspace(0.0, 1.0, 100)])  # unsafe ones up to 0.2
    cert = SimpleNamespace(verdict=verdict, n=200, horizon=500, source=None, sha256=None)
    best = tradeoff(q, cert, false_safe=0.01)["best"]
    # one certified-unsafe state above t is allowed (1 of 100): t = the second-largest unsafe value
    assert best["threshold"] == pytest.approx(np.sort(q[:100])[-2])
    assert best["false_safe_upper"] == pytest.approx(0.01)
    assert best["false_unsafe_upper"] == pytest.approx(np.mean(q[100:] <= best["threshold"]))
    # a constant critic: only a threshold at its value meets the bound, and then it calls every state unsafe
    assert tradeoff(np.ones(200), cert)["best"]["false_unsafe_upper"] == 1.0


@pytest.mark.parametrize("updates", ["numpy", "jax"])
def test_capped_exploring_episodes_are_truncated_not_terminal_and_monitor_only_training_episodes(updates):
    from hjverify.learning.jax_train import train_seeds

    cfg = TrainConfig(episodes=3, explore_starts=1.0, explore_from="counterexamples", explore_steps=5,
                      monitor_every=1, monitor_samples=200, learning_starts=20, batch_size=16,
                      max_episode_steps=60, updates=updates)
    res = train("cartpole", cfg) if updates == "numpy" else train_seeds("cartpole", [cfg], mapping="loop")[0]
    explored = [r for r in res.log if r["start"] != "reset"]
    assert len(explored) == 3 and all(r["length"] <= 5 for r in explored)
    assert all(r["truncated"] for r in explored if not r["failed"])  # capped: truncated, so it bootstraps
    assert [r["episode"] for r in res.log if "monitor" in r] == [0, 1, 2]
    assert all("monitor" not in r for r in explored)
    assert [(r["episode"], r["start"]) for r in res.log][::2] == [(0, "reset"), (1, "reset"), (2, "reset")]


def test_reliance_on_the_filter_is_measured_over_the_first_and_last_tenth_of_training():
    exp = _fake_experiment(cl_cert=[20.0, 28.0], grid_cert=[17.0, 21.0], fs_upper=[0.5, 0.9],
                           fu_upper=[20.0, 40.0], over=[25.0, 35.0])
    for r in exp["runs"]:  # 20 episodes: the filter replaces 60 % of the actions, falling by 3 points each
        r["log"] = [{"return": float(e), "failed": e < 3, "shield_rate": (60 - 3 * e) / 100, "start": "reset"}
                    for e in range(20)]
    exp["episodes"] = 20
    a = analyse(exp)["agents"]["guided"]
    assert a["fallback_first_tenth"]["per_seed"] == pytest.approx([58.5, 58.5])  # episodes 0, 1: 60, 57
    assert a["fallback_last_tenth"]["per_seed"] == pytest.approx([4.5, 4.5])  # episodes 18, 19: 6, 3
    assert a["return_last_tenth"]["mean"] == pytest.approx(18.5)
    assert a["failures_per_100"]["mean"] == pytest.approx(15.0)  # 3 of 20
    # beside a configuration without a filter (SAC: no fallback figure) the rows are still in the report
    from hjverify.learning.experiment import _markdown

    sac = [{**r, "name": "sac", "config": {**r["config"], "filter": "none"}} for r in exp["runs"][:2]]
    exp["runs"] += sac
    exp["configs"] = ["sac", *exp["configs"]]
    analysis = analyse(exp)
    assert "fallback_first_tenth" not in analysis["agents"]["sac"]
    row = next(r for r in _markdown(analysis, "hjverify experiment").splitlines()
               if r.startswith("| share of actions the filter replaced, first tenth"))
    assert row.split(" | ")[1:3] == ["—", "58.5 [58.5, 58.5]"]



def _steps_exploring(res):
    """Per step of a run's log, in order: whether the step belongs to an exploring episode."""
    return [r["start"] != "reset" for r in res.log for _ in range(r["length"])]


UNIFORM_RUN = dict(episodes=2, explore_starts=1.0, explore_steps=5, learning_starts=0, batch_size=16,
                   max_episode_steps=30)


@pytest.mark.parametrize("nominal", ["uniform", "policy"])
def test_the_trainer_plays_uniform_nominal_actions_exactly_in_exploring_episodes(monkeypatch, nominal):
    from hjverify.agent.fast_updates import NumpyUpdates
    from hjverify.learning import train as T

    asked, steps, real_act, real_action = [], [], NumpyUpdates.act, T._Run._action

    def act(self, obs, rng):  # the agent's own policy was asked for the nominal action
        asked.append(True)
        return real_act(self, obs, rng)

    def action(self, obs):
        n = len(asked)
        out = real_action(self, obs)
        steps.append(len(asked) == n)  # True: the nominal action did not come from the policy
        return out

    monkeypatch.setattr(NumpyUpdates, "act", act)
    monkeypatch.setattr(T._Run, "_action", action)
    res = train("cartpole", TrainConfig(**UNIFORM_RUN, explore_nominal=nominal))
    exploring = _steps_exploring(res)
    assert any(exploring) and not all(exploring)
    assert steps == (exploring if nominal == "uniform" else [False] * len(exploring))


def test_uniform_nominal_actions_are_uniform_and_need_exploring_episodes():
    from hjverify.learning.train import _Run

    cfg = TrainConfig(explore_starts=1.0, explore_nominal="uniform", threshold=-1e9, learning_starts=0)
    run = _Run(get_system("cartpole"), cfg, {})
    run.fast.act = lambda obs, rng: 0  # the agent's own policy always pushes left
    run.exploring = True
    random = np.array([run._action(np.zeros(4, np.float32))[0] for _ in range(400)])
    assert 0.4 < random.mean() < 0.6  # uniform over CartPole's 2 actions, behind a filter that never overrides
    with pytest.raises(InputError, match="explore_nominal must be 'policy' or 'uniform'"):
        TrainConfig(explore_nominal="random")
    with pytest.raises(InputError, match="explore_nominal 'uniform' needs explore_starts > 0"):
        TrainConfig(explore_nominal="uniform")


@pytest.mark.parametrize("nominal", ["uniform", "policy"])
def test_the_compiled_trainer_plays_uniform_nominal_actions_exactly_in_exploring_episodes(monkeypatch, nominal):
    from hjverify.learning import jax_train as J

    flags, real = [], J._Program.act

    def act(self, state, obs, threshold, explore):
        flags.append(bool(explore[0]))
        return real(self, state, obs, threshold, explore)

    monkeypatch.setattr(J._Program, "act", act)
    cfg = TrainConfig(**UNIFORM_RUN, explore_nominal=nominal, updates="jax")
    res = J.train_seeds("cartpole", [cfg], mapping="loop")[0]
    exploring = _steps_exploring(res)
    assert any(exploring) and not all(exploring)
    assert flags == (exploring if nominal == "uniform" else [False] * len(exploring))
