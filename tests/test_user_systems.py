"""A user's own system, from a file outside the package: registration, the command line, artifacts that load back in
a fresh process and never go stale, the one-file example of docs/architecture.md, the example package's entry point,
and the horizon the audit falls back to."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hjverify import FOREVER, DiskCache, get_system, load_solution, register, save_solution
from hjverify.certify import SAFE, UNDECIDED, UNSAFE, CertifySettings, certify_states, sample_states
from hjverify.certify.replay import survived
from hjverify.errors import ArtifactError, InputError
from hjverify.systems import System, available

ROOT = Path(__file__).resolve().parent.parent
DOC_EXAMPLE = re.search(r"```python\n(# mysystems.py\n.*?)```", (ROOT / "docs" / "architecture.md").read_text(),
                        re.S).group(1)
README = (ROOT / "README.md").read_text()
README_EXAMPLE = re.search(r"```python\n(# brake.py.*?)```\n+```bash\n(.*?)```", README, re.S)

LINE = textwrap.dedent('''
    from dataclasses import dataclass
    import numpy as np
    from hjverify.systems import PlotSpec, StateVar, System


    @dataclass(frozen=True)
    class LineParams:
        dt: float = 0.1
        push: float = 1.0


    class Line(System):
        """A point on a line pushed left or right; it must stay within |x| <= 1 (velocity bounded by 2)."""

        name = "{name}"
        action_labels = ("left", "right")
        plot = PlotSpec(axes=(0, 1))
        viability_cells = (64, 64)

        def __init__(self, params=None):
            self.params = params or LineParams()
            self.state_vars = (StateVar("x", "m", -1.2, 1.2, 25), StateVar("v", "m/s", -2.0, 2.0, 25))

        @property
        def actions(self):
            return np.array([[-self.params.push], [self.params.push]])

        def step(self, state, action, xp=np):
            p = self.params
            u = p.push if int(action) == 1 else -p.push
            return xp.stack([state[..., 0] + p.dt * state[..., 1], state[..., 1] + {gain} * p.dt * u], axis=-1)

        def margin(self, state, xp=np):
            return 1.0 - xp.abs(state[..., 0])
''')


def _write_system(folder: Path, module: str, name: str, gain: str = "1.0") -> str:
    (folder / f"{module}.py").write_text(LINE.format(name=name, gain=gain))
    return f"{module}:Line"


def _run(args, cwd, env=None, timeout=300):
    """hjverify in a fresh process (nothing registered but what it finds itself)."""
    res = subprocess.run([sys.executable, "-m", "hjverify", *args], cwd=cwd, capture_output=True, text=True,
                         timeout=timeout, env={**os.environ, **(env or {})})
    return res.returncode, res.stdout, res.stderr


def test_a_module_class_reference_goes_through_every_file_command(tmp_path):
    ref = _write_system(tmp_path, "line_a", "line-a")
    env = {"HJVERIFY_GRIDS": str(tmp_path / "grids")}
    rc, out, err = _run(["solve", ref, "--gamma", "1", "--out", "v.npz", "--format", "json"], tmp_path, env)
    assert rc == 0, err
    assert json.loads(out)["system"] == "line-a"
    rc, out, err = _run(["certify", ref, "--samples", "60", "--horizon", "30", "--out", "c.npz", "--format", "json"],
                        tmp_path, env)
    assert rc == 0, err
    assert json.loads(out)["undecided"] == 0
    # a fresh process cannot know the system from the file alone (a file never chooses what code runs) ...
    rc, out, err = _run(["validate", "v.npz", "--certificate", "c.npz"], tmp_path, env)
    assert rc == 2 and "not registered" in err and f"--system {ref}" in err and err.count("\n") == 1
    # ... and with --system it loads both files back and measures the grid value against the certificate
    rc, out, err = _run(["validate", "v.npz", "--certificate", "c.npz", "--system", ref, "--format", "json"],
                        tmp_path, env)
    assert rc == 0, err
    res = json.loads(out)
    assert res["samples"] == 60 and res["certificate"]["undecided"] == 0
    rc, out, err = _run(["plot", "v.npz", "--system", ref, "--out", "figs"], tmp_path, env)
    assert rc == 0 and list((tmp_path / "figs").glob("*.png")), err
    rc, out, err = _run(["bench", ref, "--certify", "10", "--format", "json"], tmp_path, env)
    assert rc == 0, err  # certification benchmarks run on any system
    assert {r["system"] for r in json.loads(out)["certify"]} == {"line-a"}
    rc, out, err = _run(["bench", ref], tmp_path, env)
    assert rc == 2 and "no benchmark grids" in err  # the sweeps need bench_grids, said in one line


def test_artifacts_record_the_system_and_a_stale_cache_is_never_reused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ref = _write_system(tmp_path, "line_b", "line-b", gain="1.0")
    system = get_system(ref)
    cache = DiskCache(tmp_path / "cache")
    from hjverify.solving import SolverSettings
    from hjverify.solving.grid import Grid

    grid, settings = Grid.for_system(system), SolverSettings(gamma=0.9)
    first = cache.solution(system, grid, settings)
    assert first.source and load_solution(first.source).system.describe() == system.describe()
    meta = json.loads(str(np.load(first.source)["metadata"]))
    assert meta["system"]["reference"] == ref and meta["system"]["fingerprint"].startswith("sha256:")
    # the same code: the cached file is reused
    assert cache.solution(system, grid, settings).sha256 == first.sha256
    # the user edits the dynamics (no parameter changes): another fingerprint, so the cache is recomputed
    _write_system(tmp_path, "line_c", "line-b", gain="2.0")  # the same name, other code
    edited = get_system("line_c:Line")
    assert edited.fingerprint() != system.fingerprint()
    again = cache.solution(edited, grid, settings)
    assert again.sha256 != first.sha256 and not np.array_equal(again.values, first.values)
    # and the old file, read explicitly, is refused as stale
    save_solution(first, tmp_path / "old.npz")
    with pytest.raises(ArtifactError, match="other code of system 'line-b'"):
        load_solution(tmp_path / "old.npz")


ENV_SYSTEM = LINE.replace("\nclass Line(System):", textwrap.dedent('''
    import gymnasium as gym


    class LineEnv(gym.Env):
        """The Line system as a Gymnasium environment of the user's own (two actions, the state as observation)."""

        def __init__(self, render_mode=None):
            self.system = Line()
            self.action_space = gym.spaces.Discrete(2)
            self.observation_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
            self.state = None

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.state = self.np_random.uniform(-0.3, 0.3, 2)
            return self.state.astype(np.float32), {{}}

        def step(self, action):
            self.state = self.system.step(self.state, int(action))
            failed = bool(self.system.margin(self.state) < 0)
            return self.state.astype(np.float32), 1.0, failed, False, {{}}


    class Line(System):''')).replace("    viability_cells = (64, 64)", """    viability_cells = (64, 64)
    env_id = "userline/Line-v0"
    env_entry_point = "{module}:LineEnv"
    episode_steps = 100""")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch's legacy ONNX exporter announces its end
def test_a_user_system_with_its_own_environment_through_the_shield_and_the_audit(tmp_path, monkeypatch):
    import gymnasium as gym
    import torch

    from hjverify import SafetyShield
    from hjverify.systems.env import make_env

    monkeypatch.chdir(tmp_path)
    (tmp_path / "lineenv_a.py").write_text(ENV_SYSTEM.format(name="line-env", gain="1.0", module="lineenv_a"))
    env, system = make_env("lineenv_a:Line")  # registers userline/Line-v0 for gymnasium too
    shield = SafetyShield(gym.make("userline/Line-v0"), system=system)
    rng = np.random.default_rng(0)
    for start in ([0.0, 0.0], [0.5, 0.4], [-0.6, -0.3]):
        _, info = shield.reset(seed=1, options={"state": np.array(start)})
        assert info["shield"]["guaranteed"]
        for _ in range(100):
            _, _, term, trunc, info = shield.step(int(rng.integers(2)))
            assert not term and not info["shield"]["failed"]
            if trunc:
                break
    # an ONNX critic of this system (a foreign critic: system and gamma on the command line), audited end to end
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    torch.onnx.export(net, (torch.zeros(3, 2),), str(tmp_path / "critic.onnx"), input_names=["obs"],
                      output_names=["q"], dynamic_axes={"obs": {0: "n"}, "q": {0: "n"}}, opset_version=17,
                      dynamo=False)
    rc, out, err = _run(["audit", "critic.onnx", "--system", "lineenv_a:Line", "--gamma", "0.9", "--samples", "150",
                         "--rollouts", "3", "--grid", "15", "--slice-points", "7", "--report", "rep", "--format",
                         "json"], tmp_path, {"HJVERIFY_GRIDS": str(tmp_path / "grids")})
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["system"] == "line-env" and rep["certified"]["n"] == 150
    filters = {r["filter"] for r in rep["closed_loop"]["rows"]}
    assert filters == {"critic", "grid Q_gamma", "certified shield"}
    shield_rows = [r for r in rep["closed_loop"]["rows"] if r["filter"] == "certified shield"]
    assert all(r["failures"] == 0 for r in shield_rows if r["starts"] == "certified safe")
    assert (tmp_path / "rep" / "report.md").exists()
    # a checkpoint trained on this system, audited on the command line in a fresh process (--system finds it)
    rc, _, err = _run(["train", "lineenv_a:Line", "--episodes", "2", "--max-episode-steps", "20", "--threshold-rule",
                       "fixed", "--monitor-every", "0", "--batch-size", "8", "--learning-starts", "8", "--out",
                       "ck.safetensors"], tmp_path, {"HJVERIFY_GRIDS": str(tmp_path / "grids")})
    assert rc == 0, err
    rc, out, err = _run(["audit", "ck.safetensors", "--system", "lineenv_a:Line", "--samples", "150", "--rollouts",
                         "2", "--grid", "15", "--slice-points", "0", "--report", "rep2", "--format", "json"],
                        tmp_path, {"HJVERIFY_GRIDS": str(tmp_path / "grids")})
    assert rc == 0, err
    assert json.loads(out)["system"] == "line-env" and (tmp_path / "rep2" / "report.md").exists()


def test_a_declared_version_is_the_fingerprint():
    class Versioned(System):
        name, action_labels, version = "versioned", ("a",), "3"

        def __init__(self, params=None):
            self.params, self.state_vars = params, ()

        actions = property(lambda self: np.zeros((1, 1)))

        def step(self, state, action, xp=np):
            return state

        def margin(self, state, xp=np):
            return state[..., 0]

    assert Versioned.fingerprint() == "version:3"


def test_register_reads_the_name_from_the_class_and_refuses_what_is_not_a_system(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ref = _write_system(tmp_path, "line_d", "line-d")
    from hjverify.entrypoints import load

    register(load("line_d:Line"))
    assert "line-d" in available() and get_system("line-d").name == "line-d"
    with pytest.raises(InputError, match="System subclass"):
        register(object)
    with pytest.raises(InputError, match="cannot import module"):
        get_system("no_such_module_xyz:Thing")
    with pytest.raises(InputError, match="not a hjverify.systems.System subclass"):
        get_system("json:JSONDecoder")
    assert ref == "line_d:Line"


def test_the_one_file_example_of_the_architecture_docs_runs_end_to_end(tmp_path):
    (tmp_path / "mysystems.py").write_text(DOC_EXAMPLE)
    env = {"HJVERIFY_GRIDS": str(tmp_path / "grids")}
    rc, out, err = _run(["solve", "mysystems:Brake", "--gamma", "1", "--out", "brake.npz", "--format", "json"],
                        tmp_path, env)
    assert rc == 0, err
    assert 0.3 < json.loads(out)["safe_fraction"] < 0.95
    rc, out, err = _run(["certify", "mysystems:Brake", "--samples", "200", "--horizon", "100", "--out", "c.npz",
                         "--format", "json"], tmp_path, env)
    assert rc == 0, err
    c = json.loads(out)
    assert c["undecided"] == 0 and c["safe"] > 50 and c["unsafe"] > 20
    # no invariant set for ever (the cells cannot see a car stop): the honest answer is fast, and nothing is safe
    rc, out, err = _run(["certify", "mysystems:Brake", "--samples", "100", "--horizon", "inf", "--out", "ci.npz",
                         "--format", "json"], tmp_path, env, timeout=120)
    assert rc == 0, err
    ci = json.loads(out)
    assert ci["safe"] == 0 and ci["unsafe"] > 0 and ci["seconds"] < 60
    rc, out, err = _run(["validate", "brake.npz", "--system", "mysystems:Brake", "--certificate", "c.npz",
                         "--format", "json"], tmp_path, env)
    assert rc == 0, err
    v = json.loads(out)
    assert v["positive"]["certified_unsafe"]["share"] < 0.05  # the exact (failure-terminal) grid is nearly sound


def test_the_one_file_example_of_the_readme_runs_as_written(tmp_path):
    code, commands = README_EXAMPLE.group(1), README_EXAMPLE.group(2)
    (tmp_path / "brake.py").write_text(code)
    env = {"HJVERIFY_GRIDS": str(tmp_path / "grids")}
    lines = [ln.split() for ln in commands.strip().splitlines()]
    assert len(lines) == 3 and all(ln[0] == "hjverify" for ln in lines)
    for argv in lines:
        rc, out, err = _run([*argv[1:], "--format", "json"], tmp_path, env)
        assert rc == 0, (argv, err)
    res = json.loads(out)  # the last command, validate: the grid value measured against the certificate
    assert res["samples"] == 200 and res["certificate"]["undecided"] == 0


def test_certificates_of_a_user_system_are_sound(tmp_path, monkeypatch):
    """Every witness replays; every refutation withstands an exhaustive search of the action sequences."""
    monkeypatch.chdir(tmp_path)
    system = get_system(_write_system(tmp_path, "line_e", "line-e"))
    states = sample_states(system, 150, seed=4)
    cert = certify_states(system, states, 25)
    safe, unsafe = cert.verdict == SAFE, cert.verdict == UNSAFE
    assert np.all(survived(system, states[safe], cert.witness_actions[safe]) == 25)
    for i in np.flatnonzero(unsafe)[:40]:  # 2^k sequences, k = the refutation step
        front = states[i][None]
        front = front[system.margin(front) >= 0]  # refuted at step 0: failed already
        for _ in range(int(cert.refuted_by[i])):
            front = np.concatenate([system.step(front, a) for a in range(2)])
            front = front[system.margin(front) >= 0]
        assert len(front) == 0
    assert not np.any(cert.verdict == UNDECIDED)


def test_a_time_limit_leaves_the_open_states_undecided_and_says_so():
    di = get_system("double-integrator")
    states = sample_states(di, 400, seed=9)
    full = certify_states(di, states, 200)
    cut = certify_states(di, states, 200, CertifySettings(time_limit=1e-6))  # after the strategy's set-up
    assert cut.info["time_limit"] == {"seconds": 1e-6, "reached": True} and "time_limit" not in full.info
    assert np.sum(cut.verdict == UNDECIDED) > np.sum(full.verdict == UNDECIDED)
    # what was decided before the limit is still proven, and agrees with the full run
    decided = cut.verdict != UNDECIDED
    assert np.array_equal(cut.verdict[decided], full.verdict[decided])
    safe = cut.verdict == SAFE
    assert np.all(survived(di, states[safe], cut.witness_actions[safe]) == 200)


def test_for_ever_without_an_invariant_set_is_an_honest_undecided(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mysystems_b.py").write_text(DOC_EXAMPLE.replace('name = "brake"', 'name = "brake-b"'))
    brake = get_system("mysystems_b:Brake")
    cert = certify_states(brake, sample_states(brake, 60, seed=1), FOREVER)
    assert cert.info["invariant_set"] is None and not np.any(cert.verdict == SAFE)
    assert cert.counts()["unsafe"] > 0 and cert.seconds < 30


def test_the_audit_of_a_system_without_an_episode_or_invariant_set_uses_a_finite_horizon(tmp_path, monkeypatch):
    from hjverify.evaluate.audit import AuditSettings, run_audit
    from hjverify.evaluate.critics import grid_critic
    from hjverify.solving import SolverSettings
    from hjverify.solving.grid import Grid

    monkeypatch.chdir(tmp_path)
    (tmp_path / "mysystems_c.py").write_text(DOC_EXAMPLE.replace('name = "brake"', 'name = "brake-c"'))
    brake = get_system("mysystems_c:Brake")
    cache = DiskCache(tmp_path / "cache")
    grid = Grid.for_system(brake, (41, 21))
    critic = grid_critic(cache.solution(brake, grid, SolverSettings(gamma=0.9)))
    rep = run_audit(critic, AuditSettings(samples=120, rollouts=0, slice_points=0), grid=grid, cache=cache)
    assert rep.certified["horizon"] == 100 and "no certified invariant set" in rep.info["horizon_note"]
    assert rep.certified["undecided"] == 0  # for 100 steps everything is decided


def test_the_example_package_installs_and_is_found_by_its_entry_point(tmp_path):
    target = tmp_path / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                          "--target", str(target), str(ROOT / "examples" / "dubins_car")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    env = {"PYTHONPATH": str(target), "HJVERIFY_GRIDS": str(tmp_path / "grids")}
    rc, out, err = _run(["solve", "dubins", "--grid", "21,21,16", "--gamma", "1", "--out", "d.npz", "--format",
                         "json"], tmp_path, env)
    assert rc == 0, err
    assert json.loads(out)["system"] == "dubins"
    # the file loads back in a fresh process: the entry point registers the system (no --system needed)
    rc, out, err = _run(["plot", "d.npz", "--out", "figs", "--format", "json"], tmp_path, env)
    assert rc == 0, err
    assert len(json.loads(out)["figures"]) == 2  # the system's two heading cuts


def test_register_makes_the_environment_and_the_shield_reads_a_bare_time_limit(tmp_path, monkeypatch):
    """``register(MyClass)`` registers its Gymnasium environment at once (gym.make works without a make_env
    first), and the shield takes its episode from a TimeLimit wrapper even on an environment without a spec."""
    import importlib

    import gymnasium as gym

    from hjverify import SafetyShield
    from hjverify.systems import register

    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "lineenv_r.py").write_text(ENV_SYSTEM.format(name="line-env-r", gain="1.0", module="lineenv_r")
                                           .replace("userline/Line-v0", "userline/LineR-v0"))
    mod = importlib.import_module("lineenv_r")
    register(mod.Line)
    env = gym.make("userline/LineR-v0")
    assert env.spec.max_episode_steps == mod.Line.episode_steps
    bare = gym.wrappers.TimeLimit(mod.LineEnv(), 17)
    assert bare.spec is None or bare.spec.max_episode_steps in (None, 17)
    assert SafetyShield(bare, system="line-env-r").horizon == 17
    assert SafetyShield(gym.make("userline/LineR-v0", max_episode_steps=9), system="line-env-r").horizon == 9


MISTAKES = {  # a line of LINE replaced by another, and what the one-line error must say
    "three labels for two actions": ('action_labels = ("left", "right")', 'action_labels = ("left", "right", "up")',
                                     r"actions has shape \[2, 1\] for 3 action_labels"),
    "actions a vector": ("return np.array([[-self.params.push], [self.params.push]])",
                         "return np.array([-self.params.push, self.params.push])", r"actions has shape \[2\]"),
    "step without xp": ("def step(self, state, action, xp=np):", "def step(self, state, action):",
                        r"unexpected keyword argument 'xp'"),
    "margin keeps a dimension": ("return 1.0 - xp.abs(state[..., 0])", "return 1.0 - xp.abs(state[..., :1])",
                                 r"margin of 64 states has shape \[64, 1\], not \[64\]"),
    "margin a number": ("return 1.0 - xp.abs(state[..., 0])", "return 1.0", r"margin of 64 states has shape \[\]"),
    "NaN in the margin": ("return 1.0 - xp.abs(state[..., 0])", "return 1.0 - xp.abs(state[..., 0]) + 0 * xp.log("
                          "state[..., 0])", r"margin is not finite at state"),
    "NaN in the step": ("state[..., 1] + 1.0 * p.dt * u]", "state[..., 1] + 1.0 * p.dt * u + 0 * xp.sqrt("
                        "state[..., 0])]", r"step gives non-finite values from state .* under action 0"),
    "step in place": ("u = p.push if int(action) == 1 else -p.push", "u = p.push if int(action) == 1 else -p.push"
                      "\n        state[..., 1] += 0.0 * u + 1e-3", r"step writes into the states it is given"),
    "params a dict": ("self.params = params or LineParams()", "self.params = params or {'dt': 0.1, 'push': 1.0}",
                      r"params must be an instance of a frozen dataclass"),
    "params not frozen": ("@dataclass(frozen=True)\nclass LineParams", "@dataclass\nclass LineParams",
                          r"params \(LineParams\) must be a frozen dataclass: declare it @dataclass\(frozen=True\)"),
    "low above high": ('StateVar("x", "m", -1.2, 1.2, 25)', 'StateVar("x", "m", 1.2, -1.2, 25)',
                       r"needs finite bounds with low <= high"),
    "a Python if on the states": ("return 1.0 - xp.abs(state[..., 0])",
                                  "return 1.0 if state[..., 0] > 0 else -1.0", r"raised ValueError: The truth value"),
}


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_a_system_that_breaks_the_contract_is_a_one_line_error_when_it_is_loaded(tmp_path, monkeypatch, mistake):
    old, new, message = MISTAKES[mistake]
    text = LINE.format(name="line-m", gain="1.0")
    assert old in text
    module = "line_m_" + re.sub(r"\W", "_", mistake)  # a module of its own: imports are cached by name
    (tmp_path / f"{module}.py").write_text(text.replace(old, new))
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(InputError, match=message) as err:
        get_system(f"{module}:Line")
    assert "\n" not in str(err.value) and "How to add a system" in str(err.value)
    rc, out, err_text = _run(["solve", f"{module}:Line", "--out", "v.npz"], tmp_path)  # the command line too
    assert rc == 2 and "breaks the System contract" in err_text and "Traceback" not in err_text
    assert not (tmp_path / "v.npz").exists()


def test_no_witness_survives_through_a_state_that_is_not_a_number():
    di = get_system("double-integrator")  # a margin through which NaN passes as NaN: NaN < 0 is false
    starts = np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, np.inf]])
    assert survived(di, starts, np.zeros((3, 4), np.int64)).tolist() == [4, -1, -1]


def test_a_built_in_name_is_not_taken_and_a_file_gets_the_form_that_names_it(tmp_path, monkeypatch):
    (tmp_path / "line_cp.py").write_text(LINE.format(name="cartpole", gain="1.0"))
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(InputError, match="'cartpole' is hjverify's built-in CartPole; give your system another"):
        get_system("line_cp:Line")
    assert get_system("cartpole").__class__.__module__ == "hjverify.systems.cartpole"
    for given in ("line_cp.py", "./line_cp.py", "line_cp.py:Line", f"{tmp_path}/line_cp.py:Line"):
        with pytest.raises(InputError, match=r"without \.py or folders: 'line_cp:YourClass'"):
            get_system(given)


def test_an_environment_the_default_link_cannot_read_says_to_give_a_link():
    import gymnasium as gym

    from hjverify.systems.env import EnvLink

    class NoState(gym.Env):  # keeps its state under another name
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(InputError, match=r"keeps no \.state.*System\.env_link = 'module:Class'"):
        EnvLink(get_system("double-integrator")).state(NoState())

    class Typo(get_system("double-integrator").__class__):
        env_id, env_entry_point = "usertypo/Nowhere-v0", "hjverify.systems.double_integrator:NoSuchEnv"

    with pytest.raises(InputError, match=r"cannot make the environment 'usertypo/Nowhere-v0'.*NoSuchEnv"):
        EnvLink(Typo()).make()
