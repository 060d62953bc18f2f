"""γ schedules, the compiled updates against torch, the certified threshold, the audit inside training, ONNX
export, the SafetyFilter wrapper and the experiment's smoke run."""

import copy
import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from hjverify import SafetyFilter, get_system
from hjverify.agent.agent import Agent
from hjverify.agent.checkpoint import load_checkpoint, save_checkpoint
from hjverify.agent.config import RECIPES, TrainConfig
from hjverify.certify import SAFE, UNDECIDED, UNSAFE
from hjverify.cli import main
from hjverify.errors import InputError
from hjverify.evaluate.critics import load_critic
from hjverify.learning.replay import ReplayBuffer
from hjverify.learning.threshold import _fs_upper, certified_threshold
from hjverify.learning.train import train

SHARE_GRIDS = True  # the runs here certify the same held-out samples (conftest)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_gamma_schedule_anneals_towards_its_end():
    cfg = TrainConfig(**RECIPES["annealed"])
    gammas = [cfg.safety_gamma_at(e) for e in range(100)]
    assert gammas[0] == 0.9 and gammas[9] == 0.9 and gammas[10] == pytest.approx(0.95)
    assert gammas[20] == pytest.approx(0.975) and cfg.final_gamma_safety == 0.999
    assert all(a <= b for a, b in zip(gammas, gammas[1:])) and max(gammas) == 0.999
    assert TrainConfig().safety_gamma_at(57) == 0.99  # constant without an end
    for bad in ({"gamma_safety_end": 1.0}, {"gamma_safety_end": 0.5}, {"gamma_safety_decay": 1.0}):
        with pytest.raises(InputError):
            TrainConfig(**bad)


@pytest.mark.parametrize("penalty", [0.0, 10.0])
def test_numpy_updates_equal_the_torch_updates_step_for_step(penalty):
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = TrainConfig(safety_penalty=penalty, threshold=0.01)
    a1 = Agent(4, 2, cfg, np.array([2.4, 4, 0.21, 4]), 0.05)
    a2 = copy.deepcopy(a1)
    buf = ReplayBuffer(4, 1000, rng)
    for _ in range(600):
        buf.add(rng.normal(size=4), rng.integers(2), 1.0, rng.normal(size=4), rng.random() < 0.1,
                rng.random() < 0.1, rng.normal() * 0.05, rng.normal() * 0.05)
    fast = a2.numpy_updates()
    for _ in range(8):
        b = buf.sample_numpy(64)
        bt = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}
        assert a1.update_safety(bt) == pytest.approx(fast.safety_step(b, a2.gamma_safety), rel=1e-5)
        l1, l2 = a1.update_sac(bt), fast.sac_step(b)
        for k in l1:
            assert l1[k] == pytest.approx(l2[k], rel=1e-5, abs=1e-6)
    for name in ("safety", "safety_target", "q", "q_target", "policy"):
        for p, q in zip(getattr(a1, name).parameters(), getattr(a2, name).parameters()):
            torch.testing.assert_close(p.detach(), q.detach(), atol=1e-6, rtol=1e-5)
    assert float(a1.log_alpha.detach()) == pytest.approx(float(a2.log_alpha.detach()), abs=1e-7)


def test_compiled_adam_is_torchs_and_flushes_subnormal_moments_but_keeps_nan():
    """The compiled Adam equals ``torch.optim.Adam`` step for step; a gradient that stays 0 decays its first moment
    by 0.9 a step, and where torch's passes through the subnormals (~1e-41 after 800 steps) ours is exactly 0,
    with the same parameters; a NaN gradient still makes a NaN parameter."""
    from hjverify.agent.fast_updates import _Adam

    tiny = np.finfo(np.float32).tiny
    p = np.array([0.5, -0.25, 0.1], np.float32)
    opt = _Adam([p], lr=1e-3)
    tp = torch.tensor(p.copy(), requires_grad=True)
    topt = torch.optim.Adam([tp], lr=1e-3)
    for g in [[1e-4, -2e-4, 3e-2]] + [[0.0, 0.0, 3e-2]] * 800:
        opt.grads[0][:] = g
        opt.step()
        tp.grad = torch.tensor(g, dtype=torch.float32)
        topt.step()
    m_torch = topt.state[tp]["exp_avg"].numpy()
    assert 0 < abs(m_torch[0]) < tiny and 0 < abs(m_torch[1]) < tiny  # torch's moments are subnormal here
    m = opt._m[0]
    assert m[0] == 0 and m[1] == 0 and m[2] == pytest.approx(m_torch[2], rel=1e-5)
    assert np.all((opt._v[0] == 0) | (opt._v[0] >= tiny))
    np.testing.assert_allclose(p, tp.detach().numpy(), rtol=1e-5, atol=1e-7)
    opt.grads[0][:] = [np.nan, 0.0, 3e-2]
    opt.step()
    assert np.isnan(p[0]) and np.isfinite(p[1:]).all()


@pytest.mark.parametrize("bad", ["g2", "obs2"])
def test_compiled_updates_keep_a_nan_target_as_torch_does(bad):
    """One failed row with a NaN successor margin, or one row with a NaN successor state: torch's safety loss is
    NaN and so must the compiled one be (a silently finite target would hide the corruption)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    agent = Agent(4, 2, TrainConfig(), np.array([2.4, 4, 0.21, 4]), 0.05)
    twin = copy.deepcopy(agent)
    buf = ReplayBuffer(4, 100, rng)
    for _ in range(64):
        buf.add(rng.normal(size=4), rng.integers(2), 1.0, rng.normal(size=4), False, False, 0.01, 0.01)
    b = buf.sample_numpy(64)
    b["failed"][0] = bad == "g2"
    b[bad][0] = np.nan
    bt = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()}
    assert np.isnan(twin.update_safety(bt))
    assert np.isnan(agent.numpy_updates().safety_step(b, agent.gamma_safety))


def test_an_agent_with_compiled_updates_copies_and_pickles():
    import pickle

    agent = Agent(4, 2, TrainConfig(), np.array([2.4, 4, 0.21, 4]), 0.05)
    fast = agent.numpy_updates()
    other = copy.deepcopy(agent)
    assert pickle.loads(pickle.dumps(agent)).numpy_updates() is not fast
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(4, 100, rng)
    for _ in range(64):
        buf.add(rng.normal(size=4), rng.integers(2), 1.0, rng.normal(size=4), False, False, 0.01, 0.01)
    before = [p.detach().clone() for p in agent.safety.parameters()]
    other.numpy_updates().safety_step(buf.sample_numpy(64), 0.99)  # the copy's memory, not the original's
    assert all(torch.equal(p, q) for p, q in zip(before, agent.safety.parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(before, other.safety.parameters()))


def test_numpy_acting_equals_torch_acting():
    agent = Agent(4, 2, TrainConfig(), np.array([2.4, 4, 0.21, 4]), 0.05)
    fast = agent.numpy_updates()
    obs = np.random.default_rng(1).normal(size=(200, 4)).astype(np.float32)
    r1, r2 = np.random.default_rng(0), np.random.default_rng(0)
    assert [agent.act(o, r1) for o in obs] == [fast.act(o, r2) for o in obs]
    np.testing.assert_allclose([fast.q_safe(o) for o in obs], [agent.q_safe(o) for o in obs], atol=1e-7)


class _Cert:
    def __init__(self, verdict):
        self.verdict = np.asarray(verdict)
        self.n = len(self.verdict)
        self.horizon = 500
        self.sha256 = "x"


@given(st.lists(st.tuples(st.floats(-1, 1), st.sampled_from([SAFE, UNSAFE, UNDECIDED])), min_size=1, max_size=60),
       st.floats(0, 0.5))
def test_certified_threshold_is_the_smallest_that_meets_epsilon(pairs, eps):
    q = np.array([p[0] for p in pairs])
    cert = _Cert([p[1] for p in pairs])
    choice = certified_threshold(q, cert, eps)
    t = choice["threshold"]
    assert t >= 0
    # the rate at t, counted directly from the definition (undecided called safe count as errors)
    safe = q > t
    unsafe, und = cert.verdict == UNSAFE, cert.verdict == UNDECIDED
    den = unsafe.sum() + (safe & und).sum()
    direct = ((safe & unsafe).sum() + (safe & und).sum()) / den if den else 0.0
    assert choice["false_safe_upper"] == pytest.approx(direct)
    if choice["met"]:
        assert direct <= eps + 1e-12
        cand = np.unique(np.concatenate([[0.0], q[q >= 0]]))
        smaller = cand[cand < t]
        assert np.all(_fs_upper(q, cert.verdict, smaller) > eps)  # no smaller candidate meets it
    else:
        assert t == max(0.0, q.max())


@pytest.fixture(scope="module")
def annealed_run():
    cfg = TrainConfig(**{**RECIPES["annealed"], "gamma_safety_period": 1, "monitor_every": 2, "monitor_samples": 60,
                         "threshold_samples": 60, "threshold_episodes": 3}, episodes=4, learning_starts=20,
                      batch_size=16)
    return train("cartpole", cfg)


def test_annealed_training_monitors_and_chooses_its_threshold(annealed_run, tmp_path):
    res = annealed_run
    assert [r["gamma_safety"] for r in res.log] == pytest.approx([0.9, 0.95, 0.975, 0.9875])
    mon = [r for r in res.log if "monitor" in r]
    assert [r["episode"] for r in mon] == [1, 3]
    for r in mon:
        fs = r["monitor"]["false_safe"]
        assert 0 <= fs["lower"] <= fs["upper"] <= 1
    ch = res.threshold_choice
    assert ch["rule"] == "certified+closed-loop" and ch["certified"]["sample"]["seed"] == 2
    assert ch["threshold"] >= ch["certified"]["threshold"] >= 0
    tried = ch["tried"]  # raised step by step until a held-out closed loop survived (or the best one)
    assert [r["threshold"] for r in tried] == sorted(r["threshold"] for r in tried) and tried[0]["threshold"] > 0
    assert ch["failures"] == min(r["failures"] for r in tried)
    assert ch["failures"] > 0 or tried[-1]["failures"] == 0
    path = save_checkpoint(res.agent, get_system("cartpole"), res.config, tmp_path / "a.safetensors",
                           threshold_choice=ch)
    agent, meta = load_checkpoint(path)
    assert meta["gamma_safety"] == pytest.approx(0.9875) and meta["threshold"] == ch["threshold"]
    assert agent.gamma_safety == pytest.approx(0.9875)
    c = load_critic(path)  # the audit uses the γ the critic ended with, and the deployed threshold
    assert c.gamma == pytest.approx(0.9875) and c.threshold == ch["threshold"]


def test_export_onnx_evaluates_like_the_checkpoint(annealed_run, tmp_path, capsys):
    res = annealed_run
    ck = save_checkpoint(res.agent, get_system("cartpole"), res.config, tmp_path / "a.safetensors",
                         threshold_choice=res.threshold_choice)
    out = tmp_path / "critic.onnx"
    assert main(["export", str(ck), "--onnx", str(out)]) == 0
    capsys.readouterr()
    onnx_c, ck_c = load_critic(out), load_critic(ck)
    assert (onnx_c.kind, onnx_c.system_name) == ("onnx", "cartpole")
    assert onnx_c.gamma == ck_c.gamma and onnx_c.threshold == ck_c.threshold
    x = np.random.default_rng(0).uniform(-2, 2, size=(300, 4)).astype(np.float32)
    np.testing.assert_allclose(onnx_c(x), ck_c(x), atol=1e-6)
    assert main(["export", str(tmp_path / "missing.safetensors"), "--onnx", str(out)]) == 2


def test_safety_filter_wrapper_filters_with_the_critic(annealed_run, tmp_path):
    res = annealed_run
    ck = save_checkpoint(res.agent, get_system("cartpole"), res.config, tmp_path / "a.safetensors")
    env = SafetyFilter(gym.make("CartPole-v1"), ck, threshold=10.0)  # trusts no action: always the argmax
    obs, _ = env.reset(seed=0)
    crit = load_critic(ck)
    for _ in range(20):
        q = crit(np.asarray(obs, np.float32)[None])[0]
        obs, _, term, trunc, info = env.step(0)
        assert info["filter"]["overridden"] and info["filter"]["action"] == int(np.argmax(q))
        if term or trunc:
            break
    assert env.overrides == env.steps > 0
    env = SafetyFilter(gym.make("CartPole-v1"), ck, threshold=-10.0)  # trusts every action
    env.reset(seed=0)
    f = env.step(1)[4]["filter"]
    assert f["overridden"] is False and f["action"] == 1
    with pytest.raises(InputError, match="actions"):
        SafetyFilter(gym.make("hjverify/Kart-v0"), ck)


def test_training_behind_the_certified_shield_never_fails():
    res = train("cartpole", TrainConfig(filter="shield", episodes=3, learning_starts=20, batch_size=16,
                                        max_episode_steps=120))
    assert not any(r["failed"] for r in res.log) and all(r["length"] == 120 for r in res.log)


def test_experiment_quick_runs_end_to_end(tmp_path, capsys):
    rc = main(["experiment", "cartpole", "--quick", "--workers", "1", "--out", str(tmp_path / "exp"),
               "--format", "json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and set(out["agents"]) == {"sac", "paper", "annealed", "annealed_certified", "explore",
                                              "explore_certified", "guided", "guided_certified", "guided_uniform",
                                              "guided_uniform_certified", "shield", "penalty"}
    assert out["agents"]["shield"]["failures_per_100"]["mean"] == 0.0
    assert out["agents"]["shield"]["cl_reset"]["mean"] == 0.0
    assert out["agents"]["sac"]["cl_reset"]["mean"] > 0  # a random policy on its own falls
    for f in ("experiment.png", "experiment.md", "experiment.json"):
        assert (tmp_path / "exp" / f).exists()
    text = (tmp_path / "exp" / "experiment.md").read_text()
    assert "certified false-safe" in text and "certified shield" in text and "soft-penalty actor" in text
    from hjverify.plotting import figure_data

    fig = figure_data(tmp_path / "exp" / "experiment.png")  # what was drawn, read back from the picture
    agents = json.loads((tmp_path / "exp" / "experiment.json").read_text())["agents"]
    assert set(fig["return"]) == set(agents)
    for f, curve in fig["return"].items():  # a curve equal to one already drawn is labelled with it, not hidden
        if "same_as" in curve:
            assert agents[f]["return_mean"] == agents[curve["same_as"]]["return_mean"]
        else:
            assert np.allclose(curve["mean"], agents[f]["return_mean"])
    for v in fig["monitor"].values():
        assert all(0 <= x <= 100 for x in v["false_safe_upper"] + v["false_unsafe_upper"])
    assert set(fig["fallback"]) == {"paper", "annealed", "annealed_certified", "explore", "explore_certified",
                                    "guided", "guided_certified", "guided_uniform", "guided_uniform_certified",
                                    "shield"}  # the filtered ones
    for f, v in fig["fallback"].items():  # the intervention breakdown: each episode's share of fallback actions
        v = fig["fallback"][v["same_as"]] if "same_as" in v else v
        assert np.allclose(v["mean"], agents[f]["fallback"]["mean"]) and all(0 <= x <= 100 for x in v["mean"])
    assert fig["bars"]["cl_reset"] == {f: a["cl_reset"]["mean"] for f, a in out["agents"].items()}


def test_the_soft_penalty_actor_moves_probability_off_actions_the_safety_critic_calls_unsafe():
    """Seed §3.3: J(π) − β·E_π[1{Q_safe(s, a) < threshold}]. With the task critic indifferent between the two
    actions and the safety critic calling action 0 unsafe everywhere, the policy steps away from action 0 far
    more with β > 0 than without (where only the entropy term moves it)."""
    obs = np.random.default_rng(2).normal(size=(256, 4)).astype(np.float32)
    p0 = {}
    for beta in (0.0, 10.0):
        torch.manual_seed(0)
        agent = Agent(4, 2, TrainConfig(safety_penalty=beta, lr=1e-2), np.ones(4), 1.0)
        with torch.no_grad():  # task critic: 0 for both actions; safety critic: −1 for action 0, +1 for action 1
            for w in agent.q.weights:
                w.zero_()
            for b in agent.q.biases:
                b.zero_()
            agent.safety.twin.weights[-1].zero_()
            agent.safety.twin.biases[-1].copy_(torch.tensor([-1.0, 1.0]))
        b = {"obs": torch.from_numpy(obs), "obs2": torch.from_numpy(obs), "act": torch.zeros(256, dtype=torch.long),
             "rew": torch.zeros(256), "term": torch.ones(256, dtype=torch.bool)}
        before = torch.softmax(agent.policy(b["obs"]), -1)[:, 0].mean().item()
        for _ in range(20):
            agent.update_sac(b)
        p0[beta] = torch.softmax(agent.policy(b["obs"]), -1)[:, 0].mean().item() - before
    assert p0[10.0] < p0[0.0] - 0.2  # (without the penalty only the entropy term moves it, towards uniform)
    with pytest.raises(InputError, match="safety_penalty"):
        TrainConfig(safety_penalty=-1.0)
