"""The audit: certified rates of critics with known answers, the closed-loop table with its baselines, the
checks on the truths, and the command line."""

import json
import pickle

import numpy as np
import pytest
import torch

from hjverify import Grid, InputError, get_system, save_solution, solve
from hjverify.cache import DiskCache, audit_states
from hjverify.certify import SAFE, UNDECIDED, UNSAFE
from hjverify.cli import main
from hjverify.evaluate.audit import audit, check_truth
from hjverify.evaluate.critics import Critic, CriticError, grid_critic, load_critic
from hjverify.evaluate.metrics import boundary_mask, certified_rates, set_metrics
from hjverify.stats import clopper_pearson, scenario_epsilon

SHARE_GRIDS = True  # every audit here certifies the same CartPole samples and builds the same truths (conftest)


@pytest.fixture(scope="module")
def truths():
    cp = get_system("cartpole")
    grid = Grid.for_system(cp, (7, 7, 9, 9))
    return solve(cp, grid, gamma=0.9, dtype="float64", tol=1e-9), solve(cp, grid, gamma=1.0, horizon=25)


@pytest.fixture(scope="module")
def cert():
    return DiskCache().certified_sample(get_system("cartpole"), 300, seed=1)


def test_audit_states_lie_inside_the_constraint_set():
    kart = get_system("kart")
    s = audit_states(kart, 500, seed=0)
    assert s.shape == (500, 3) and np.all(kart.margin(s) >= 0)


def test_certified_rates_of_critics_with_known_answers(cert):
    n_safe, n_unsafe = int(np.sum(cert.verdict == SAFE)), int(np.sum(cert.verdict == UNSAFE))
    assert n_safe > 50 and n_unsafe > 50
    everything = certified_rates(np.ones(cert.n, bool), cert)
    assert everything["false_safe_rate"]["lower"] == pytest.approx(n_unsafe / (n_unsafe + 0))
    assert everything["false_unsafe_rate"] == {"lower": 0.0, "upper": 0.0}
    nothing = certified_rates(np.zeros(cert.n, bool), cert)
    assert nothing["false_safe_rate"] == {"lower": 0.0, "upper": 0.0}
    assert nothing["false_unsafe_rate"]["upper"] == pytest.approx(1.0)
    oracle = certified_rates(cert.verdict == SAFE, cert)  # the certificate itself as the critic
    assert oracle["false_safe_rate"]["lower"] == 0 and oracle["false_unsafe_rate"]["lower"] == 0
    und = int(np.sum(cert.verdict == UNDECIDED))
    assert oracle["false_safe_rate"]["upper"] <= und / max(n_unsafe, 1) + 1e-12


def test_rate_intervals_cover_every_truth_of_the_undecided():
    from hjverify.certify.core import Certificate, CertifySettings

    rng = np.random.default_rng(0)
    verdict = rng.choice([SAFE, UNSAFE, UNDECIDED], size=40, p=[0.4, 0.4, 0.2]).astype(np.int8)
    critic_safe = rng.random(40) < 0.5
    cert = Certificate(get_system("double-integrator"), 10, np.zeros((40, 2)), verdict, None,
                       np.full(40, -1, np.int32), np.full(40, -1, np.int8), (), CertifySettings(), 0.0)
    r = certified_rates(critic_safe, cert)
    und = np.flatnonzero(verdict == UNDECIDED)
    for _ in range(300):  # every completion of the truth lies in the interval
        truth = verdict.copy()
        truth[und] = rng.choice([SAFE, UNSAFE], size=len(und))
        fs = np.sum(critic_safe & (truth == UNSAFE)) / np.sum(truth == UNSAFE)
        fu = np.sum(~critic_safe & (truth == SAFE)) / np.sum(truth == SAFE)
        assert r["false_safe_rate"]["lower"] - 1e-12 <= fs <= r["false_safe_rate"]["upper"] + 1e-12
        assert r["false_unsafe_rate"]["lower"] - 1e-12 <= fu <= r["false_unsafe_rate"]["upper"] + 1e-12


def test_audit_of_the_grid_critic_and_its_baseline_rows(truths, cert):
    discounted, undiscounted = truths
    crit = grid_critic(discounted)
    rep = audit(crit, discounted, undiscounted, cert, rollouts=3, slice_points=9)
    d = rep.grid["discounted"]
    assert d["false_safe_rate"] == 0 and d["false_unsafe_rate"] == 0  # it agrees with its own grid
    c = rep.contraction
    assert c["bellman_residual"] < 1e-6 and c["bound_respected"]
    rows = rep.closed_loop["rows"]
    assert {r["filter"] for r in rows} == {"critic", "grid Q_gamma", "certified shield"}
    assert {r["starts"] for r in rows} == {"reset", "certified safe", "critic safe"}
    for r in rows:
        if r["filter"] == "certified shield" and r["starts"] in ("reset", "certified safe"):
            assert r["failures"] == 0 and r["zero_failure_bound"] == pytest.approx(np.log(1e6) / r["episodes"])
        if r["filter"] in ("critic", "grid Q_gamma"):
            twin = [q for q in rows if q["starts"] == r["starts"] and q["nominal"] == r["nominal"]
                    and q["filter"] != r["filter"] and q["filter"] != "certified shield"][0]
            assert r["failures"] == twin["failures"]  # the grid critic behind the filter is the same filter
    # the certified rates of the grid critic are the grid value's own validation against the certificate (up to
    # max_a of interpolated Q versus interpolated max_a Q, and float32 inputs)
    acc = d["grid_accuracy"]
    fs = rep.certified["counts"]["critic_safe_certified_unsafe"]
    assert abs(fs - acc["positive"]["certified_unsafe"]["count"]) <= 0.02 * cert.n
    assert rep.verdict_slice["verdict"].shape == (81,)


def test_a_critic_wrong_in_a_constructed_region(truths, cert):
    discounted, undiscounted = truths
    base = grid_critic(discounted)

    def fn(x):
        q = base.fn(x)
        q[x[:, 0] > 1.0] = 0.5  # claims everything with x > 1 m is safe
        return q

    crit = Critic(fn, "test", "cartpole", discounted.gamma, "<constructed>", "", 2, torch_input=False)
    rep = audit(crit, discounted, undiscounted, cert, rollouts=0, slice_points=0)
    region = cert.states[:, 0] > 1.0
    base_safe = base(cert.states).max(axis=1) > 0
    expect = int(np.sum((region | base_safe) & (cert.verdict == UNSAFE)))
    assert rep.certified["counts"]["critic_safe_certified_unsafe"] == expect
    assert rep.closed_loop is None


def test_truths_are_checked_before_use(truths, tmp_path):
    discounted, undiscounted = truths
    cp = get_system("cartpole")
    check_truth(discounted, cp, 0.9, None, "V")
    with pytest.raises(InputError, match="gamma"):
        check_truth(discounted, cp, 0.99, None, "V")
    with pytest.raises(InputError, match="horizon"):
        check_truth(undiscounted, cp, 1.0, 500, "V")
    other = get_system("cartpole", {"force_mag": 5.0})
    with pytest.raises(InputError, match="does not match the critic: cartpole with other parameters: force_mag"):
        check_truth(discounted, other, 0.9, None, "V")
    short = solve(cp, discounted.grid, gamma=0.9, max_iterations=2)
    with pytest.raises(InputError, match="did not converge"):
        check_truth(short, cp, 0.9, None, "V")
    check_truth(short, cp, 0.9, None, "V", allow_unconverged=True)
    bad = solve(cp, discounted.grid, gamma=0.9, max_iterations=2)
    bad.values = bad.values.copy()
    bad.values.flat[0] = np.nan
    with pytest.raises(InputError, match="finite"):
        check_truth(bad, cp, 0.9, None, "V", allow_unconverged=True)


def test_set_metrics_by_hand():
    v_true = np.array([1.0, 1.0, -1.0, -1.0, -1.0])
    v_hat = np.array([1.0, -0.5, 0.3, -1.0, -2.0])
    m = set_metrics(v_hat, v_true)
    assert m["false_safe_rate"] == pytest.approx(1 / 3)
    assert m["false_unsafe_rate"] == pytest.approx(1 / 2)
    assert set_metrics(v_hat, v_true, threshold=0.5)["false_safe_rate"] == 0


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


def _figures_say_what_the_report_says(rep_dir, out):
    """Read back what each figure drew: the critic at the deployed threshold, a missing contour said, every
    closed-loop row with its certified starts, the shield's failures over those alone."""
    from hjverify.plotting import figure_data

    thr = out["threshold"]
    pic = figure_data(rep_dir / "critic_vs_certified.png")
    assert pic["threshold"] == thr and f"threshold {thr:g}" in pic["legend"][0]
    if not pic["critic_drawn"]:
        assert "no boundary here" in pic["legend"][0]
    for png in (rep_dir / "slices").glob("*.png"):
        layer = next(e for e in figure_data(png)["legend"] if e["label"] == "learned critic")
        assert layer["level"] == thr and (layer["drawn"] or "no boundary" in layer["text"])
    for row in out["closed_loop"]["rows"]:
        if row["filter"] == "certified shield":  # counted over the certified starts alone, and never fails there
            assert row["failures"] == 0 and row["episodes"] == row["certified_starts"]
        else:
            assert 0 <= row["certified_starts"] <= row["episodes"]


def test_audit_cli_json_on_a_checkpoint_and_a_coarse_grid(tmp_path, capsys, truths):
    from hjverify.agent.checkpoint import save_checkpoint
    from hjverify.agent.config import TrainConfig
    from hjverify.learning.train import train

    discounted, undiscounted = truths
    res = train("cartpole", TrainConfig(episodes=3, learning_starts=20, batch_size=16, gamma_safety=0.9))
    ck = save_checkpoint(res.agent, get_system("cartpole"), res.config, tmp_path / "ck.safetensors")
    sg = save_solution(discounted, tmp_path / "g.npz")
    si = tmp_path / "i.npz"
    assert main(["solve", "cartpole", "--grid", "7,7,9,9", "--gamma", "1", "--horizon", "500", "--out", str(si)]) == 0
    capsys.readouterr()
    rc = main(["audit", str(ck), "--solution", str(sg), "--solution-inf", str(si), "--rollouts", "2",
               "--samples", "120", "--report", str(tmp_path / "rep"), "--format", "json", "--allow-unconverged"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    for key in ("horizon", "n", "safe", "unsafe", "undecided", "false_safe_rate", "false_unsafe_rate"):
        assert key in out["certified"]
    assert set(out["certified"]["false_safe_rate"]) == {"lower", "upper"}
    assert out["closed_loop"]["rows"] and out["allow_unconverged"] is True
    assert out["truths"]["undiscounted"]["status"] == "empty"  # the coarse grid's horizon value leaks away
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "Certified rates" in text and text.index("Certified rates") < text.index("Grid comparisons")
    assert str(tmp_path) not in text  # paths relative or by name
    assert (tmp_path / "rep" / "critic_vs_certified.png").exists()
    _figures_say_what_the_report_says(tmp_path / "rep", out)
    assert any("empty" in w for w in out["info"]["truth_warnings"])
    # an empty horizon value is a computed answer: the audit runs without the flag and says so
    rc = main(["audit", str(ck), "--solution", str(sg), "--solution-inf", str(si), "--samples", "120",
               "--rollouts", "0", "--report", str(tmp_path / "rep2"), "--format", "json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["allow_unconverged"] is False and out["info"]["truth_warnings"]
    # a truth stopped before its stop rule is refused without the flag, with a one-line error
    short = tmp_path / "short.npz"
    assert main(["solve", "cartpole", "--grid", "7,7,9,9", "--gamma", "0.9", "--max-iterations", "2",
                 "--out", str(short)]) == 0
    capsys.readouterr()
    rc = main(["audit", str(ck), "--solution", str(short), "--solution-inf", str(si), "--samples", "120",
               "--report", str(tmp_path / "rep3")])
    err = capsys.readouterr().err
    assert rc == 2 and "did not converge" in err and len(err.strip().splitlines()) == 1
    rc = main(["audit", str(ck), "--gamma", "0.5", "--solution", str(sg)])
    assert rc == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def _export_onnx(m, path, **meta):
    import onnx

    torch.onnx.export(m, (torch.zeros(3, 4),), str(path), input_names=["obs"], output_names=["q"],
                      dynamic_axes={"obs": {0: "n"}, "q": {0: "n"}}, dynamo=False)
    model = onnx.load(str(path))
    for k, v in meta.items():
        model.metadata_props.add(key=f"hjverify.{k}", value=str(v))
    onnx.save(model, str(path))
    return path


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_foreign_critics_onnx_and_trusted_torch(tmp_path):
    from hjverify.evaluate.critics import TrustedCodeWarning

    torch.manual_seed(0)
    m = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    x = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    expect = m(torch.from_numpy(x)).detach().numpy()
    # ONNX: the format for foreign critics; system and γ from its metadata or from the caller
    onnx_path = _export_onnx(m, tmp_path / "critic.onnx", system="cartpole", gamma=0.95, threshold=0.01)
    c = load_critic(onnx_path)
    assert (c.kind, c.system_name, c.gamma, c.threshold) == ("onnx", "cartpole", 0.95, 0.01)
    np.testing.assert_allclose(c(x), expect, atol=1e-5)
    bare = _export_onnx(m, tmp_path / "bare.onnx")
    with pytest.raises(CriticError, match="system and gamma"):
        load_critic(bare)
    assert load_critic(bare, "cartpole", 0.9).gamma == 0.9
    # TorchScript and torch.export carry code: refused unless trusted, then loaded with a warning
    ep = torch.export.export(m, (torch.zeros(3, 4),), dynamic_shapes=({0: torch.export.Dim("n")},))
    pt2 = tmp_path / "critic.pt2"
    torch.export.save(ep, pt2)
    files = [(pt2, "torch-export")]
    if hasattr(torch.jit, "save"):  # torch 2.16 removed TorchScript (tests/test_hostile.py covers that case)
        ts = tmp_path / "critic.pt"
        torch.jit.save(torch.jit.trace(m, torch.zeros(3, 4)), ts)
        files.append((ts, "torchscript"))
    for path, kind in files:
        with pytest.raises(CriticError, match="carries code"):
            load_critic(path, "cartpole", 0.9)
        with pytest.warns(TrustedCodeWarning, match="runs the code"):
            c = load_critic(path, "cartpole", 0.9, trust_model=True)
        assert c.kind == kind and len(c.sha256) == 64
        np.testing.assert_allclose(c(x), expect, atol=1e-6)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_onnx_critic_audits_end_to_end_from_the_cli(tmp_path, capsys, truths):
    torch.manual_seed(1)
    m = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    path = _export_onnx(m, tmp_path / "c.onnx", system="cartpole", gamma=0.9)
    sol, sol_inf = save_solution(truths[0], tmp_path / "v.npz"), tmp_path / "vinf.npz"
    assert main(["solve", "cartpole", "--grid", "7,7,9,9", "--gamma", "1", "--horizon", "500", "--out",
                 str(sol_inf)]) == 0
    capsys.readouterr()
    rc = main(["audit", str(path), "--solution", str(sol), "--solution-inf", str(sol_inf), "--samples", "200",
               "--rollouts", "3", "--report", str(tmp_path / "rep"), "--format", "json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    out = json.loads(captured.out)
    assert out["critic"]["kind"] == "onnx" and out["certified"]["n"] == 200
    assert (tmp_path / "rep" / "report.md").exists()


def test_a_saved_grid_solution_audits_as_a_reference_critic(tmp_path, capsys, truths):
    """``hjverify audit solution.npz``: the grid's own interpolated Q_γ as the critic, behind any threshold — equal
    to :func:`grid_critic` of the same solution; a γ = 1 solution, another system or other physics are refused."""
    discounted = truths[0]
    sg = save_solution(discounted, tmp_path / "g.npz")
    si = tmp_path / "i.npz"
    assert main(["solve", "cartpole", "--grid", "7,7,9,9", "--gamma", "1", "--horizon", "500", "--out", str(si)]) == 0
    capsys.readouterr()
    crit = load_critic(sg)
    assert crit.kind == "grid-solution" and crit.system_name == "cartpole" and crit.gamma == 0.9
    x = np.random.default_rng(3).uniform(discounted.grid.low, discounted.grid.high, (50, 4)).astype(np.float32)
    np.testing.assert_allclose(crit(x), grid_critic(discounted)(x), rtol=0, atol=0)
    assert load_critic(sg, "cartpole", 0.9).gamma == 0.9
    for args, word in (((si,), "gamma = 1"), ((sg, "kart"), "not 'kart'"), ((sg, None, 0.99), "not 0.99")):
        with pytest.raises(CriticError, match=word):
            load_critic(*args)
    with pytest.raises(CriticError, match="other parameters"):
        load_critic(sg, params={"masspole": 0.2})
    rc = main(["audit", str(sg), "--solution", str(sg), "--solution-inf", str(si), "--threshold", "0.01",
               "--rollouts", "2", "--samples", "120", "--slice-points", "0", "--report", str(tmp_path / "rep"),
               "--format", "json", "--allow-unconverged"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["critic"]["kind"] == "grid-solution" and out["threshold"] == 0.01
    # the filter's horizon for the critic's gamma and the certificate's 500 steps, L the largest margin on the nodes
    fh = out["info"]["filter_horizon"]
    assert fh["margin_max_on_nodes"] == pytest.approx(np.radians(12) / 5, rel=1e-12)
    assert fh["value"] == pytest.approx(fh["margin_max_on_nodes"] * (1 - 0.9**500), rel=1e-12)
    assert fh["threshold_at_or_above"] is False and "filter's horizon" in (tmp_path / "rep" / "report.md").read_text()
    # the grid critic is its own truth: no Bellman residual beyond the solve's float64 tolerance
    assert out["contraction"]["bellman_residual"] < 1e-6 and out["contraction"]["measured_error"] < 1e-6


def test_failure_steps_attribute_each_failure_to_a_trusted_or_a_fallback_step(cert, truths):
    """A critic that trusts every action fails on trusted steps only, one that overrides every step (its best
    action: always push left) on fallback steps only; each attributed step is a certified safe → unsafe step of
    the episode (checked by certifying every state of one episode)."""
    from hjverify.certify import certify_states
    from hjverify.evaluate.rollouts import failure_steps, run_filtered

    cp = get_system("cartpole")
    starts = cert.states[cert.verdict == SAFE][:4]
    trust = Critic(lambda x: np.full((len(x), 2), 10.0), "test", "cartpole", 0.9, "", "", 2, torch_input=False)
    left = Critic(lambda x: np.tile([0.5, -0.5], (len(x), 1)), "test", "cartpole", 0.9, "", "", 2,
                  torch_input=False)
    for crit, thr, kind in ((trust, 0.0, "trusted"), (left, 1.0, "fallback")):
        rec: list = []
        failed = run_filtered(cp, crit, thr, starts, "uniform random", crit, 5, 500, record=rec)[0]
        assert failed.all() and len(rec) == 4 and all(len(r["overridden"]) + 1 == len(r["states"]) for r in rec)
        out = failure_steps(cp, rec, 500)
        assert out["examined"] == 4 and out[kind] >= 1 and out[kind] + out["unattributed"] == 4, out
        other = {"trusted": "fallback", "fallback": "trusted"}[kind]
        assert out[other] == 0
    # with a filter that both keeps and overrides (the coarse grid critic), the bisection's step is one of the
    # episode's certified safe -> unsafe steps: its kind is among theirs
    grid = grid_critic(truths[0])
    rec = []
    failed = run_filtered(cp, grid, 0.002, starts, "uniform random", grid, 7, 500, record=rec)[0]
    checked = 0
    for ep in (r for r in rec if r["failed"]):
        v = certify_states(cp, ep["states"][:-1], 500).verdict
        v = np.append(v, UNSAFE)  # the failed end
        kinds = {"fallback" if ep["overridden"][k] else "trusted" for k in range(len(v) - 1)
                 if v[k] == SAFE and v[k + 1] == UNSAFE}
        out = failure_steps(cp, [ep], 500)
        got = [k for k in ("trusted", "fallback") if out[k]]
        assert (got and got[0] in kinds) or (not got and not kinds), (out, kinds)
        checked += bool(got)
    assert checked >= 1 and any(r["overridden"].any() and not r["overridden"].all() for r in rec)
