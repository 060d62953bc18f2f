import json
import pickle

import numpy as np
import pytest
import torch

from hjverify import Grid, get_system, solve
from hjverify.audit import audit, boundary_mask, clopper_pearson, scenario_epsilon, set_metrics
from hjverify.cli import main
from hjverify.critics import Critic, CriticError, grid_critic, load_critic


@pytest.fixture(scope="module")
def truths():
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, (7, 7, 9, 9))
    return solve(cp, grid, gamma=0.9, dtype="float64", tol=1e-9), solve(cp, grid, gamma=1.0, horizon=25)


def test_grid_solution_as_critic_has_zero_error(truths):
    sol_g, sol_inf = truths
    rep = audit(grid_critic(sol_g), sol_g, sol_inf, rollouts=0)
    d = rep.discounted
    assert d["false_safe_rate"] == 0 and d["false_unsafe_rate"] == 0
    assert d["state_action"]["false_safe_rate"] == 0 and d["state_action"]["false_unsafe_rate"] == 0
    assert d["value_error"]["max_abs"] < 1e-6  # float32 inputs: nodes are rounded
    c = rep.contraction
    assert c["bellman_residual"] < 1e-6 and c["bound_respected"]
    # against V_∞ only the optimism of discounting remains: never false-unsafe
    assert sol_inf.safe_fraction > 0.05
    assert rep.undiscounted["false_unsafe_rate"] == 0


def test_critic_wrong_in_a_constructed_region(truths):
    sol_g, sol_inf = truths
    base = grid_critic(sol_g)
    grid = sol_g.grid

    def fn(x):
        q = base.fn(x)
        wrong = x[:, 0] > 1.0  # claims everything with x > 1 m is safe, with value 0.5
        q[wrong] = 0.5
        return q

    crit = Critic(fn, "test", "cartpole", sol_g.gamma, "<constructed>", "", 2)
    rep = audit(crit, sol_g, sol_inf, rollouts=0)
    states = grid.states().reshape(-1, 4)
    v = sol_g.values.reshape(-1)
    region = states[:, 0] > 1.0
    expect_fs = np.sum(region & (v <= 0)) / np.sum(v <= 0)
    assert rep.discounted["false_safe_rate"] == pytest.approx(expect_fs)
    assert rep.discounted["false_unsafe_rate"] == 0
    assert rep.discounted["false_safe_fraction"] == pytest.approx(np.sum(region & (v <= 0)) / len(v))
    assert rep.discounted["value_error"]["max_abs"] == pytest.approx(np.max(0.5 - v[region]))
    c = rep.contraction
    assert c["bound_respected"] and c["measured_error"] <= c["error_bound"] + 1e-9
    assert c["bellman_residual"] > 0.1


def test_set_metrics_by_hand():
    v_true = np.array([1.0, 1.0, -1.0, -1.0, -1.0])
    v_hat = np.array([1.0, -0.5, 0.3, -1.0, -2.0])
    m = set_metrics(v_hat, v_true)
    assert m["false_safe_rate"] == pytest.approx(1 / 3)
    assert m["false_unsafe_rate"] == pytest.approx(1 / 2)
    assert m["false_safe_fraction"] == pytest.approx(1 / 5)
    assert m["value_error"]["max_abs"] == pytest.approx(1.5)


def test_boundary_mask():
    v = np.array([[1.0, 1.0, -1.0, -1.0]])
    assert boundary_mask(v).tolist() == [[False, True, True, False]]


def test_bounds():
    lo, hi = clopper_pearson(0, 100)
    assert lo == 0 and hi == pytest.approx(1 - 0.025 ** (1 / 100), rel=1e-9)
    assert scenario_epsilon(75683, 1e-16) <= 1e-3 < scenario_epsilon(75600, 1e-16)


class _Evil:
    """Unpickling this runs a shell command that creates the file named by ``flag``."""

    def __init__(self, flag):
        self.flag = str(flag)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.flag}",))


def _mlp():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))


def test_malicious_pickle_refused_runs_nothing(tmp_path):
    flag = tmp_path / "pwned"
    bare = tmp_path / "evil.pt"
    bare.write_bytes(pickle.dumps(_Evil(flag)))
    with pytest.raises(CriticError, match="never loaded"):
        load_critic(bare, "cartpole", 0.9)
    zipped = tmp_path / "evil_zip.pt"
    torch.save({"format": "hjverify.checkpoint", "payload": _Evil(flag)}, zipped)  # torch.save pickles it
    with pytest.raises(CriticError, match="refused"):
        load_critic(zipped)
    assert not flag.exists()


def test_foreign_torchscript_and_export(tmp_path, truths):
    sol_g, sol_inf = truths
    m = _mlp()
    ts = tmp_path / "critic.pt"
    torch.jit.save(torch.jit.trace(m, torch.zeros(3, 4)), ts)
    ep = torch.export.export(m, (torch.zeros(3, 4),), dynamic_shapes=({0: torch.export.Dim("n")},))
    pt2 = tmp_path / "critic.pt2"
    torch.export.save(ep, pt2)
    x = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    expect = m(torch.from_numpy(x)).detach().numpy()
    for path, kind in ((ts, "torchscript"), (pt2, "torch-export")):
        c = load_critic(path, "cartpole", 0.9)
        assert c.kind == kind and len(c.sha256) == 64
        np.testing.assert_allclose(c(x), expect, atol=1e-6)
        rep = audit(c, sol_g, sol_inf, rollouts=3)
        assert rep.closed_loop["episodes"] == 3 and rep.closed_loop["nominal_policy"] == "uniform random"
    with pytest.raises(CriticError, match="system and gamma"):
        load_critic(ts)


def test_bad_shapes_and_nan(tmp_path):
    wrong = torch.nn.Linear(4, 3)
    p = tmp_path / "wrong.pt"
    torch.jit.save(torch.jit.trace(wrong, torch.zeros(2, 4)), p)
    with pytest.raises(CriticError, match=r"\[N, 2\]"):
        load_critic(p, "cartpole", 0.9)

    class NaNNet(torch.nn.Module):
        def forward(self, x):
            return torch.full((x.shape[0], 2), float("nan"))

    q = tmp_path / "nan.pt"
    torch.jit.save(torch.jit.script(NaNNet()), q)
    with pytest.raises(CriticError, match="NaN"):
        load_critic(q, "cartpole", 0.9)
    with pytest.raises(CriticError, match="unknown system"):
        load_critic(q, "nope", 0.9)


def test_audit_cli_json_on_checkpoint(tmp_path, capsys, truths):
    from hjverify import save_solution
    from hjverify.learning import TrainConfig, save_checkpoint, train

    sol_g, sol_inf = truths
    res = train("cartpole", TrainConfig(episodes=3, learning_starts=20, batch_size=16, gamma_safety=0.9))
    ck = save_checkpoint(res.agent, get_system("cartpole"), res.config, tmp_path / "ck.pt")
    sg = save_solution(sol_g, tmp_path / "g.npz")
    si = save_solution(sol_inf, tmp_path / "i.npz")
    rc = main(["audit", str(ck), "--solution", str(sg), "--solution-inf", str(si), "--rollouts", "4",
               "--samples", "200", "--report", str(tmp_path / "rep"), "--format", "json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    for key in ("system", "gamma", "n_states", "discounted", "undiscounted", "bellman_residual", "error_bound",
                "certified_fraction", "closed_loop"):
        assert key in out
    for part in ("discounted", "undiscounted"):
        for key in ("false_safe_rate", "false_unsafe_rate", "false_safe_fraction", "false_unsafe_fraction",
                    "tolerant", "state_action", "value_error"):
            assert key in out[part]
    assert out["closed_loop"]["nominal_policy"] == "checkpoint policy"
    text = (tmp_path / "rep" / "report.md").read_text()
    assert res.agent is not None and "sha256" in text and "hjverify audit" in text
    assert (tmp_path / "rep" / "error_histogram.png").exists()
    # gamma mismatch between checkpoint and --gamma: one-line error
    rc = main(["audit", str(ck), "--gamma", "0.5", "--solution", str(sg)])
    assert rc == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
