import json
import pickle

import numpy as np
import pytest
import torch

from hjverify import Grid, get_system, solve
from hjverify.agent.agent import safety_target
from hjverify.agent.checkpoint import load_checkpoint, save_checkpoint
from hjverify.agent.config import TrainConfig
from hjverify.cli import main
from hjverify.errors import CheckpointError
from hjverify.evaluate.filter import least_restrictive
from hjverify.learning.train import train
from hjverify.solving.bellman import safety_backup

SHARE_GRIDS = True  # the runs here certify the same held-out samples (conftest)


def test_safety_target_on_hand_made_batch():
    gamma = 0.9
    g = torch.tensor([1.0, 0.5, 0.2, 0.3])
    g2 = torch.tensor([0.8, -0.1, 0.1, 0.7])
    failed = torch.tensor([False, True, False, False])  # row 1 is a failure transition
    q_next = torch.tensor([[0.3, 0.6], [5.0, 5.0], [0.05, -0.2], [9.0, 1.0]])
    y = safety_target(g, g2, failed, q_next, gamma)
    expect = torch.tensor([
        0.1 * 1.0 + 0.9 * min(1.0, 0.6),  # ordinary: exact max over next actions
        0.1 * 0.5 + 0.9 * min(0.5, -0.1),  # failure: margin of the failed state, the bootstrap is ignored
        0.1 * 0.2 + 0.9 * min(0.2, 0.05),
        0.1 * 0.3 + 0.9 * min(0.3, 9.0),  # truncation is an ordinary (bootstrapped) step: min with g
    ])
    torch.testing.assert_close(y, expect)


@pytest.mark.parametrize("name, shape", [("double-integrator", (7, 7)), ("kart", (9, 7, 5))])
def test_learner_backup_is_the_solver_backup_on_a_tiny_problem(name, shape):
    """The learner's target, applied with the exact next-state values, reproduces the grid Q: one failure rule on
    both sides (a failed successor is terminal with its own margin)."""
    system = get_system(name)
    grid = Grid.for_system(system, shape)
    gamma = 0.8
    sol = solve(system, grid, gamma=gamma, dtype="float64", tol=1e-12)
    q_grid = sol.q_values().reshape(system.n_actions, -1).T  # [N, A]
    states = grid.states().reshape(-1, grid.ndim)
    g = torch.tensor(system.margin(states))
    for a in range(system.n_actions):
        nxt = system.step(states, a)
        g2 = torch.tensor(system.margin(nxt))
        failed = g2 < 0
        v_next = torch.tensor(sol.value_at(nxt))
        ok = ~torch.isnan(v_next) | failed  # non-failed successors that leave the box are the solver's only extra rule
        q_like = torch.where(torch.isnan(v_next), torch.zeros_like(v_next), v_next)[:, None].repeat(1, 2)
        y = safety_target(g, g2, failed, q_like, gamma)
        np.testing.assert_allclose(y[ok].numpy(), q_grid[ok.numpy(), a], atol=1e-9)
        if name == "kart":
            assert bool(ok.all())  # the kart's box contains every state that has not failed
    assert safety_backup(0.5, 0.2, 1.0) == 0.2


def test_filter_choice_rule():
    q = np.array([[0.2, -0.1, 0.05], [-0.3, -0.2, -0.5], [0.0, 0.1, -1.0]])
    nominal = np.array([1, 0, 0])
    act, hit = least_restrictive(q, nominal, threshold=0.0)
    assert act.tolist() == [0, 1, 1]  # unsafe nominal -> argmax; q == threshold is not trusted
    assert hit.tolist() == [True, True, True]
    act, hit = least_restrictive(q, np.array([0, 0, 1]), threshold=0.0)
    assert act.tolist() == [0, 1, 1] and hit.tolist() == [False, True, False]
    a, h = least_restrictive(q[0], 2, threshold=0.1)
    assert (a, h) == (0, True)


@pytest.fixture(scope="module")
def tiny_run():
    return train("cartpole", TrainConfig(episodes=4, learning_starts=20, batch_size=16, seed=3))


def test_training_logs_and_seeding(tiny_run):
    log = tiny_run.log
    assert len(log) == 4
    for rec in log:
        for key in ("return", "length", "failed", "truncated", "overrides", "shield_rate", "alpha",
                    "q_loss", "safety_loss", "policy_loss"):
            assert key in rec
        assert rec["failed"] != rec["truncated"] or not rec["failed"]
    again = train("cartpole", TrainConfig(episodes=4, learning_starts=20, batch_size=16, seed=3))
    assert [r["return"] for r in again.log] == [r["return"] for r in log]


def test_checkpoint_round_trip_and_system_check(tiny_run, tmp_path):
    from safetensors import safe_open

    path = save_checkpoint(tiny_run.agent, get_system("cartpole"), tiny_run.config, tmp_path / "c.safetensors")
    with safe_open(str(path), framework="pt") as f:  # a plain safetensors file any tool can read
        meta = json.loads(f.metadata()["hjverify"])
        assert "safety.q1.net.0.weight" in f.keys()
    assert meta["format_version"] == 2
    assert meta["system"]["name"] == "cartpole" and meta["gamma_safety"] == 0.99
    assert meta["observation"]["names"] == ["x", "x_dot", "theta", "theta_dot"]
    assert meta["architecture"]["hidden"] == [64, 64] and "torch" in meta["libraries"]
    agent, meta2 = load_checkpoint(path, "cartpole")
    x = torch.randn(5, 4)
    torch.testing.assert_close(agent.safety(x), tiny_run.agent.safety(x))
    torch.testing.assert_close(agent.policy(x), tiny_run.agent.policy(x))
    with pytest.raises(CheckpointError, match="not 'kart'"):
        load_checkpoint(path, "kart")


class _Evil:
    def __init__(self, flag):
        self.flag = str(flag)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.flag}",))


def test_malicious_checkpoint_is_refused_and_runs_nothing(tmp_path):
    flag = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"format": "hjverify.checkpoint", "x": _Evil(flag)}, f)
    with pytest.raises(CheckpointError, match="bare pickle, refused"):
        load_checkpoint(path)
    assert not flag.exists()


def test_train_cli_tiny(tmp_path, capsys):
    out = tmp_path / "ck.safetensors"
    rc = main(["train", "cartpole", "--recipe", "paper", "--episodes", "2", "--seed", "1", "--filter", "none",
               "--out", str(out), "--format", "json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["episodes"] == 2 and s["filter"] == "none" and s["shield_rate"] == 0.0
    for key in ("returns", "failures", "shield_rate", "checkpoint", "log"):
        assert key in s
    assert out.exists() and (tmp_path / "ck.jsonl").read_text().count("\n") == 2
    rc = main(["train", "double-integrator"])
    assert rc == 2 and "trainable systems" in capsys.readouterr().err
    rc = main(["train", "cartpole", "--gamma-safety", "1.0"])
    assert rc == 2 and "gamma_safety" in capsys.readouterr().err


def test_train_kart_tiny():
    r = train("kart", TrainConfig(episodes=2, learning_starts=10, batch_size=8, max_episode_steps=30))
    assert len(r.log) == 2 and r.env_steps > 0


def test_a_run_without_updates_warns_and_a_failed_threshold_check_fails_the_command(tmp_path, monkeypatch, capsys):
    from hjverify.agent.config import RECIPES
    from hjverify.learning import train as train_module

    small = {"threshold_samples": 60, "monitor_samples": 60}  # held-out samples: their size is not the point here
    res = train("cartpole", TrainConfig(**{**RECIPES["paper"], **small, "episodes": 2, "seed": 3}))
    assert res.gradient_updates == 0 and res.env_steps < 256
    assert any("no gradient updates" in w for w in res.warnings())
    assert res.threshold_verified is None  # the paper's fixed threshold has no check to fail
    failed = {"rule": "certified+closed-loop", "threshold": 0.044, "episodes": 30, "failures": 30, "verified": False,
              "tried": []}
    monkeypatch.setattr(train_module, "train", lambda *a, **k: (setattr(res, "threshold_choice", failed), res)[1])
    out = tmp_path / "c.safetensors"
    samples = ["--threshold-samples", "60", "--monitor-samples", "60"]
    rc = main(["train", "cartpole", "--episodes", "2", *samples, "--out", str(out), "--format", "json"])
    cap = capsys.readouterr()
    data = json.loads(cap.out)
    assert rc == 1 and out.is_file()  # written for inspection, but the command fails
    assert data["threshold_verified"] is False and data["gradient_updates"] == 0 and len(data["warnings"]) == 2
    assert "WARNING: no gradient updates" in cap.err and "closed-loop check failed" in cap.err
    assert main(["train", "cartpole", "--episodes", "2", *samples, "--out", str(out), "--force",
                 "--allow-unverified-threshold"]) == 0
    text = capsys.readouterr().out
    assert "CHECK FAILED, 30 of 30 check episodes failed" in text and "gradient updates" in text
