"""Inputs a user or a file hands over: unbounded sizes, file names made from numbers, names that try to break out of
a report, odd arrays, checkpoints whose claims disagree with their tensors or with the system audited, angles
anywhere for the compiled interval rules, and a kart start that has already failed."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hjverify  # noqa: F401  (registers hjverify/Kart-v0)
from hjverify import get_system
from hjverify.agent.checkpoint import save_checkpoint
from hjverify.agent.config import TrainConfig
from hjverify.certify import UNSAFE, certify_states
from hjverify.cli import main
from hjverify.errors import CheckpointError, CriticError, InputError
from hjverify.evaluate.critics import load_critic
from tests.helpers import one_line_error


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from hjverify.learning.train import train

    res = train("cartpole", TrainConfig(episodes=1, learning_starts=10, batch_size=8, hidden=(8, 8)))
    return save_checkpoint(res.agent, get_system("cartpole"), res.config,
                           tmp_path_factory.mktemp("ck") / "ck.safetensors")


def _rewrite(src, dst, edit_meta=None, edit_tensors=None):
    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(str(src), framework="pt") as f:
        meta = json.loads(f.metadata()["hjverify"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if edit_meta:
        edit_meta(meta)
    if edit_tensors:
        edit_tensors(tensors)
    dst.write_bytes(save(tensors, metadata={"hjverify": json.dumps(meta)}))
    return dst


# ---------------------------------------------------------------------------------------------------------
# Item 7: sizes estimated before anything is allocated


def test_huge_samples_and_states_are_refused_with_the_figure(tmp_path, capsys, monkeypatch):
    one_line_error(capsys, main(["certify", "cartpole", "--samples", str(10 ** 12), "--out",
                                 str(tmp_path / "c.npz")]), "TiB")
    assert not (tmp_path / "c.npz").exists()
    from hjverify import safeio

    np.save(tmp_path / "many.npy", np.zeros((200_000, 4), np.float32))
    with monkeypatch.context() as m:
        m.setattr(safeio, "host_memory", lambda: 64 << 20)  # a machine with 64 MiB free
        one_line_error(capsys, main(["certify", "cartpole", "--states", str(tmp_path / "many.npy"), "--out",
                                     str(tmp_path / "c.npz")]), "MiB is available")
    sol = tmp_path / "di.npz"
    assert main(["solve", "double-integrator", "--grid", "11", "--out", str(sol)]) == 0
    capsys.readouterr()
    one_line_error(capsys, main(["validate", str(sol), "--samples", str(10 ** 10)]), "TiB")
    assert not (tmp_path / "c.npz").exists()


# ---------------------------------------------------------------------------------------------------------
# Item 8: file names from numbers are bounded


def test_file_names_made_from_numbers_are_bounded(tmp_path, capsys, monkeypatch):
    from hjverify.cache import MAX_NAME, default_solution_path

    for g in (1e-300, 5e-324, 0.1 + 0.2, 1 - 1e-16):
        name = default_solution_path("cartpole", g, (41, 41, 51, 51), root="g").name
        assert len(name) <= MAX_NAME and name.endswith(".npz"), name
    names = {default_solution_path("cartpole", g, (3, 3), root="g").name for g in (1e-300, 2e-300, 5e-324)}
    assert len(names) == 3
    long_label = "x" * 400
    from hjverify.cache import default_certificate_path

    assert len(default_certificate_path("cartpole", 500, long_label).name) <= MAX_NAME
    monkeypatch.chdir(tmp_path)
    assert main(["solve", "double-integrator", "--grid", "5", "--gamma", "1e-300"]) == 0
    assert "gamma1e-300" in capsys.readouterr().out
    one_line_error(capsys, main(["solve", "double-integrator", "--grid", "5", "--out", "a" * 300 + ".npz"]),
                   "too long")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grids"]


# ---------------------------------------------------------------------------------------------------------
# Item 9: nothing from a file or a name breaks out of the report's Markdown


def test_names_cannot_inject_markup_into_a_report():
    from markdown_it import MarkdownIt

    from hjverify.evaluate.report import code_span, escape

    evil = "m\r\r<img src=x onerror=alert(1)>\r\r`\u2028<script>x</script>\x1b[31m\u202e.onnx"
    html = MarkdownIt().render(f"- model: {code_span(evil)} ({escape(evil)})\n")
    assert "<img" not in html and "<script" not in html and "\x1b" not in html and "\u202e" not in html
    assert html.count("<code>") == 1 and html.count("<li>") == 1  # still one item, one code span


@pytest.mark.slow
def test_an_audit_report_of_a_hostile_file_name_stays_markup_free(tmp_path, capsys):
    import onnx
    from markdown_it import MarkdownIt
    from onnx import helper

    from tests.helpers import onnx_model

    name = "c\r\r<img src=x onerror=alert(1)>\r\r.onnx"
    model = onnx_model([helper.make_node("MatMul", ["obs", "w"], ["q"])],
                       {"w": np.linspace(-1, 1, 8, dtype=np.float32).reshape(4, 2)})
    onnx.save(model, tmp_path / name)
    rc = main(["audit", str(tmp_path / name), "--system", "cartpole", "--gamma", "0.9", "--grid", "7,7,9,9",
               "--samples", "60", "--rollouts", "2", "--slice-points", "5", "--report", str(tmp_path / "rep")])
    assert rc == 0, capsys.readouterr().err
    html = MarkdownIt().render((tmp_path / "rep" / "report.md").read_text())
    assert "<img src=\"x\"" not in html and "onerror" not in html.replace("onerror=alert(1)&gt;", "")


# ---------------------------------------------------------------------------------------------------------
# Item 10: odd values get one-line errors


def test_odd_arrays_and_counts_get_one_line_errors(tmp_path, capsys):
    np.save(tmp_path / "zero_d.npy", np.array(1.0))
    np.save(tmp_path / "empty.npy", np.zeros((0, 2)))
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    for f, why in (("zero_d", "shape []"), ("empty", "no states"), ("cube", "shape [2, 2, 2]")):
        one_line_error(capsys, main(["certify", "double-integrator", "--states", str(tmp_path / f"{f}.npy"),
                                     "--out", str(tmp_path / "c.npz")]), why)
    sol = tmp_path / "di.npz"
    assert main(["solve", "double-integrator", "--grid", "11", "--out", str(sol)]) == 0
    capsys.readouterr()
    for n in ("-1", "0"):
        one_line_error(capsys, main(["validate", str(sol), "--samples", n]), "positive integer")
    one_line_error(capsys, main(["certify", "double-integrator", "--samples", "3", "--frontier", "0", "--out",
                                 str(tmp_path / "c.npz")]), "frontier")
    assert not (tmp_path / "c.npz").exists()


def test_checkpoint_claims_must_match_its_tensors(checkpoint, tmp_path, capsys):
    cases = {
        "type": (lambda m: m["architecture"].update(type="transformer"), None, "architecture.type"),
        "obs_scale": (lambda m: m["architecture"].update(obs_scale=[9.0, 9.0, 9.0, 9.0]), None, "obs_scale"),
        "margin": (lambda m: m["architecture"].update(margin_scale=123.0), None, "margin_scale"),
        "tensor": (None, lambda t: t["q1.obs_scale"].mul_(2.0), "obs_scale"),
    }
    for name, (em, et, why) in cases.items():
        bad = _rewrite(checkpoint, tmp_path / f"{name}.safetensors", em, et)
        with pytest.raises(CheckpointError, match=why):
            from hjverify.agent.checkpoint import load_checkpoint

            load_checkpoint(bad)
        one_line_error(capsys, main(["audit", str(bad)]), why)


def test_a_checkpoint_on_other_physics_is_audited_there_only_when_asked(checkpoint, tmp_path, capsys):
    other = _rewrite(checkpoint, tmp_path / "tau.safetensors",
                     lambda m: m["system"]["params"].update(tau=1e-6))
    c = load_critic(other)  # loading (a filter, an export) is fine
    assert c.system.params.tau == 1e-6 and not c.params_given
    one_line_error(capsys, main(["audit", str(other), "--samples", "20"]), "--system-params")
    with pytest.raises(CriticError, match="other parameters than the parameters given"):
        load_critic(other, params={"tau": 0.01})
    c = load_critic(other, params={"tau": 1e-6})
    assert c.params_given and c.system.params.tau == 1e-6
    one_line_error(capsys, main(["audit", str(other), "--system-params", "[1, 2]"]), "JSON object")
    # a foreign critic is taken for the defaults unless parameters are given
    from hjverify.evaluate.audit import AuditSettings, run_audit

    with pytest.raises(InputError, match="--system-params"):
        run_audit(load_critic(other), AuditSettings(samples=5, rollouts=0, slice_points=0))


def test_a_checkpoint_trained_on_other_code_of_its_system_is_refused_by_the_audit(checkpoint, tmp_path, capsys):
    other = _rewrite(checkpoint, tmp_path / "code.safetensors",
                     lambda m: m["system"].update(fingerprint="sha256:0123456789abcdef"))
    assert load_critic(other).system.name == "cartpole"  # loading (a filter, an export) is fine
    one_line_error(capsys, main(["audit", str(other), "--samples", "20"]), "other code of system 'cartpole'")
    with pytest.raises(CriticError, match="train it again on the current system"):
        load_critic(other, params={"tau": get_system("cartpole").params.tau})


# ---------------------------------------------------------------------------------------------------------
# Item 12: the compiled sine and cosine rules hold for any angle


@settings(max_examples=300, deadline=None)
@given(centre=st.one_of(st.floats(-1e4, 1e4), st.sampled_from([k * math.pi / 2 for k in range(-9, 10)])),
       width=st.one_of(st.floats(0.0, 8.0), st.floats(0.0, 1e-9)))
def test_compiled_trigonometric_enclosures_for_any_angle(centre, width):
    from hjverify.certify.intervals_jit import icos, isectan, isin, itan

    lo, hi = centre - width / 2, centre + width / 2
    xs = np.concatenate([np.linspace(lo, hi, 513), [lo, hi, np.nextafter(lo, hi), np.nextafter(hi, lo)]])
    xs = xs[(xs >= lo) & (xs <= hi)]
    for rule, f in ((isin, np.sin), (icos, np.cos), (itan, np.tan), (isectan, lambda t: np.tan(t) / np.cos(t))):
        a, b = rule(lo, hi)
        v = f(xs)
        assert a <= b and np.all(v >= a) and np.all(v <= b), (rule.__name__, lo, hi, a, b, v.min(), v.max())
    assert isin(-0.2, 0.3)[1] < 0.3 and icos(2.0, 2.5)[1] < 0  # still tight where the function is monotone


# ---------------------------------------------------------------------------------------------------------
# Item 13: a kart start that has already failed


def test_a_failed_kart_start_ends_at_the_first_step_as_the_certificate_says():
    kart = get_system("kart")
    rng = np.random.default_rng(0)
    cand = rng.uniform([-3.8, -1.2, 2.0], [3.8, 1.2, 14.0], size=(600, 3))
    failed = cand[np.asarray(kart.margin(cand)) < 0][:40]
    assert len(failed) == 40
    cert = certify_states(kart, failed, 300)
    assert np.all(cert.verdict == UNSAFE) and np.all(cert.refuted_by == 0)
    env = gym.make("hjverify/Kart-v0")
    for s in failed:
        _, info = env.reset(seed=0, options={"state": s})
        assert info["failed"]
        _, reward, term, trunc, info = env.step(7)
        assert term and not trunc and reward == 0.0 and info["failed_at_start"]
        assert np.array_equal(env.unwrapped.state, s)  # it did not move


def test_a_tampered_cached_sample_is_re_proven_on_request(tmp_path):
    """The audit's cached certified sample is a file too: its witnesses are replayed when read, its 'unsafe'
    verdicts trusted unless re-proven (recheck); a cache whose 'safe' verdicts were turned into 'unsafe' (and
    re-hashed) is then recomputed, and the report says how a file's verdicts were checked."""
    from dataclasses import replace

    from hjverify.cache import DiskCache
    from hjverify.certify import SAFE
    from hjverify.evaluate.report import _checked_words
    from hjverify.io import save_certificate

    system = get_system("double-integrator")
    cache = DiskCache(tmp_path)
    honest = cache.certified_sample(system, 40, 3, horizon=50)
    assert honest.checked is None and np.any(honest.verdict == SAFE) and "computed" in _checked_words(None)
    path = next(tmp_path.glob("double-integrator_audit_h50_n40_seed3*"))
    flip = honest.verdict == SAFE
    tampered = replace(honest, verdict=np.where(flip, UNSAFE, honest.verdict),
                       refuted_by=np.where(flip, 1, honest.refuted_by))
    save_certificate(tampered, path)  # re-hashed: the file is consistent, only its claims are false
    trusted = DiskCache(tmp_path).certified_sample(system, 40, 3, horizon=50)
    assert np.all(trusted.verdict[flip] == UNSAFE)
    assert "trusted" in trusted.checked["unsafe"]["checked"] and "trusted" in _checked_words(trusted.checked)
    again = DiskCache(tmp_path).certified_sample(system, 40, 3, horizon=50, recheck=True)
    assert np.array_equal(again.verdict, honest.verdict)
