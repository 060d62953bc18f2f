"""The compiled trainer (hjverify.learning.jax_train): its updates are the reference's, its environments are
Gymnasium's own, its parameters round-trip into the torch agent, and a run trains and logs like the reference."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from hjverify import get_system
from hjverify.agent.agent import Agent
from hjverify.agent.config import RECIPES, TrainConfig
from hjverify.agent.networks import margin_scale, obs_scale
from hjverify.errors import InputError
from hjverify.learning import jax_train as J
from hjverify.learning.replay import ReplayBuffer
from hjverify.learning.train import train

SHARE_GRIDS = True  # the runs here certify the same held-out samples (conftest)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _program(cfg, agent, system):
    return J._Program(cfg, system.n_actions, system.state_dim, 1.0 / obs_scale(system),
                      float(agent.safety.out_scale), agent.target_entropy, "loop")


def _batch(rng, n=64):
    buf = ReplayBuffer(4, 1000, rng)
    for _ in range(n):
        buf.add(rng.normal(size=4), rng.integers(2), 1.0, rng.normal(size=4), rng.random() < 0.1,
                rng.random() < 0.1, rng.normal() * 0.05, rng.normal() * 0.05)
    return {k: v[:n].copy() for k, v in vars(buf).items() if isinstance(v, np.ndarray)}


@pytest.mark.parametrize("penalty", [0.0, 10.0])
def test_compiled_updates_equal_the_reference_updates(penalty):
    """Same start, same minibatches: the safety, critic, policy and temperature steps and the Polyak averages
    agree with the numpy updates (themselves checked against torch) to float32 rounding, over 6 steps."""
    system = get_system("cartpole")
    torch.manual_seed(0)
    cfg = TrainConfig(safety_penalty=penalty, threshold=0.01, batch_size=64)
    a_ref = Agent(4, 2, cfg, obs_scale(system), margin_scale(system))
    a_jax = copy.deepcopy(a_ref)
    fast = a_ref.numpy_updates()
    prog = _program(cfg, a_jax, system)
    state = prog.init_state([J.agent_params(a_jax)], [0])[0]
    nets = state["nets"]
    rng = np.random.default_rng(1)
    safety = prog.jax.jit(lambda n, b: prog._safety_step(n, b, 0, None, 0.95))
    sac = prog.jax.jit(lambda n, b: prog._sac_step(n, b, 0, None))
    prog._sample = lambda buf, n, key: buf  # the whole "buffer" is the minibatch
    for _ in range(6):
        b = _batch(rng)
        bj = {k: (v.astype(np.int32) if k == "act" else v) for k, v in b.items()}
        l_ref = fast.safety_step(b, 0.95)
        nets, l_jax = safety(nets, bj)
        assert float(l_jax) == pytest.approx(l_ref, rel=1e-4)
        ref = fast.sac_step(b)
        nets, (ql, pl, ent) = sac(nets, bj)
        assert float(ql) == pytest.approx(ref["q_loss"], rel=1e-4, abs=1e-6)
        assert float(pl) == pytest.approx(ref["policy_loss"], rel=1e-4, abs=1e-6)
        assert float(ent) == pytest.approx(ref["entropy"], rel=1e-5)
    got = {k: nets[k] for k in ("pol", "q", "qt", "s", "st", "la")}
    J.load_agent_params(a_jax, prog.jax.tree.map(np.asarray, got))
    for name in ("safety", "safety_target", "q", "q_target", "policy"):
        for (k, p1), p2 in zip(getattr(a_ref, name).state_dict().items(), getattr(a_jax, name).state_dict().values()):
            np.testing.assert_allclose(p1.numpy(), p2.numpy(), rtol=1e-4, atol=2e-6, err_msg=f"{name}.{k}")
    assert a_jax.alpha == pytest.approx(a_ref.alpha, abs=1e-6)


def test_parameters_round_trip_into_the_torch_agent():
    system = get_system("kart")
    torch.manual_seed(3)
    cfg = TrainConfig()
    a = Agent(system.state_dim, system.n_actions, cfg, obs_scale(system), margin_scale(system))
    b = copy.deepcopy(a)
    with torch.no_grad():
        for p in b.parameters():
            p.add_(1.0)
    J.load_agent_params(b, J.agent_params(a))
    for (k, p1), p2 in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p1, p2), k


def test_a_run_trains_logs_and_replays_in_gymnasium():
    """Two seeds in one program: the updates counted as the reference counts them, one record per episode, and
    every episode's actions replayed in gym.make("CartPole-v1") give the same observations, length and ending."""
    cfgs = [TrainConfig(**RECIPES["paper"], episodes=6, seed=s, updates="jax", batch_size=32, learning_starts=20)
            for s in (4, 5)]
    runs = J.train_seeds("cartpole", cfgs, trace=True)
    for cfg, r in zip(cfgs, runs):
        assert len(r.log) == 6 and r.env_steps == sum(e["length"] for e in r.log)
        # updates from the step that reaches both learning_starts and batch_size, 5 per step
        assert r.gradient_updates == 5 * (r.env_steps - max(cfg.learning_starts, cfg.batch_size) + 1)
        assert all(e["safety_loss"] is not None for e in r.log[-2:])
        env = gym.make("CartPole-v1")
        for e in r.log:
            obs, _ = env.reset(seed=cfg.seed if e["episode"] == 0 else None)
            if e["episode"] == 0:
                env.action_space.seed(cfg.seed)
            assert np.array_equal(np.asarray(obs, np.float32), e["trace"]["obs"][0])
            for t, a in enumerate(e["trace"]["actions"]):
                obs, _, term, trunc, _ = env.step(int(a))
                assert np.array_equal(np.asarray(obs, np.float32), e["trace"]["obs"][t + 1])
                if term or trunc:
                    break
            assert t + 1 == e["length"] and bool(term) == e["failed"]
    assert runs[0].log[0]["return"] != runs[1].log[0]["return"] or runs[0].log[1] != runs[1].log[1]


def test_one_seed_through_train_and_a_shield_run():
    cfg = TrainConfig(**RECIPES["paper"], filter="shield", episodes=3, seed=0, updates="jax", batch_size=16,
                      learning_starts=10)
    r = train("cartpole", cfg)
    assert len(r.log) == 3 and r.gradient_updates > 0
    assert not any(e["failed"] for e in r.log)  # the certified shield never fails


def test_seeds_trained_together_must_share_their_configuration():
    with pytest.raises(InputError, match="share one configuration"):
        J.train_seeds("cartpole", [TrainConfig(seed=0, updates="jax"), TrainConfig(seed=1, lr=1e-3, updates="jax")])
    with pytest.raises(InputError, match="must differ"):
        J.train_seeds("cartpole", [TrainConfig(seed=0, updates="jax")] * 2)


def test_the_experiment_runs_on_the_compiled_trainer():
    from hjverify.learning.experiment import analyse, run_experiment
    from hjverify.learning.settings import ExperimentSettings

    exp = run_experiment("cartpole", ExperimentSettings(quick=True, trainer="jax", configs=("sac", "annealed"),
                                                        workers=1))
    runs = exp["runs"]
    # annealed's runs are evaluated twice: at the deployed threshold and at the certified one alone
    assert [r["name"] for r in runs] == ["sac", "sac"] + ["annealed", "annealed_certified"] * 2
    assert [r["config"]["seed"] for r in runs] == [0, 1, 0, 0, 1, 1]
    assert all(r["config"]["updates"] == "jax" for r in runs)
    assert all(len(r["log"]) == 3 and "closed_loop" in r["evaluation"] for r in runs)
    assert set(analyse(exp)["agents"]) == {"sac", "annealed", "annealed_certified"}
    with pytest.raises(InputError, match="trainer"):
        ExperimentSettings(trainer="tensorflow")


def test_the_batched_program_of_an_accelerator_runs_here_too():
    """mapping="vmap" (the accelerator's one batched program) gives the same bookkeeping as the CPU's loop: one
    record per episode, updates counted as the reference counts them, parameters back in torch."""
    cfgs = [TrainConfig(**RECIPES["paper"], episodes=3, seed=s, updates="jax", batch_size=16, learning_starts=10)
            for s in (0, 1)]
    runs = J.train_seeds("cartpole", cfgs, mapping="vmap")
    for cfg, r in zip(cfgs, runs):
        assert len(r.log) == 3 and r.env_steps == sum(e["length"] for e in r.log)
        assert r.gradient_updates == 5 * (r.env_steps - max(cfg.learning_starts, cfg.batch_size) + 1)
        q = r.agent.q_safe(np.zeros(4, np.float32))
        assert q.shape == (2,) and np.all(np.isfinite(q))
