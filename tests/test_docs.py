"""README and --help say what the commands do: the Commands block is the parser's, defaults are the real ones,
and following README writes nowhere but the outputs it names (never over a committed result)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hjverify import cache
from hjverify.cli import build_parser, commands_block, main

ROOT = Path(__file__).resolve().parent.parent


def _readme_block() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- commands:[^\n]*-->\n```\n(.*?)\n```\n<!-- /commands -->", text, re.S)
    assert m, "README.md lost its generated Commands block markers"
    return m.group(1)


def test_readme_commands_block_is_the_parsers():
    assert _readme_block() == commands_block(), (
        "README's Commands block differs from the parser; regenerate it with\n"
        "  python -c 'from hjverify.cli import commands_block; print(commands_block())'")


def _help(*argv) -> str:
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    return " ".join(sub.choices[argv[0]].format_help().split())


def test_help_shows_the_defaults_commands_really_use():
    train = _help("train")
    assert "(default of the annealed recipe: 0.9)" in train  # --gamma-safety
    assert "(default of the annealed recipe: certified+closed-loop)" in train
    assert "default runs/train/" in train
    assert "default runs/certificates/" in _help("certify")
    assert "default runs/audit_" in _help("audit")
    for cmd in ("validate", "audit", "certify"):
        assert re.search(r"--seed SEED\s+seed of", _help(cmd)), cmd
    for cmd in ("solve", "plot", "train", "export", "experiment", "audit", "certify"):
        assert "--force" in _help(cmd), cmd


def test_no_default_output_is_under_reports():
    root = cache.runs_folder()
    for path in (cache.default_certificate_path("cartpole", 500, "x"), cache.default_plot_dir("cartpole"),
                 cache.default_checkpoint_path("cartpole", "annealed", 0), cache.default_report_dir("cartpole"),
                 cache.default_experiment_dir("cartpole")):
        assert Path(path).parts[: len(root.parts)] == root.parts, path


def test_outputs_go_to_runs_and_are_replaced_only_with_force(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("HJVERIFY_RUNS")
    monkeypatch.delenv("HJVERIFY_GRIDS")
    assert main(["solve", "double-integrator", "--grid", "21x21", "--gamma", "0.9"]) == 0
    sol = tmp_path / "grids" / "double-integrator_gamma0.9_21x21.npz"
    assert sol.is_file()
    capsys.readouterr()
    assert main(["certify", "double-integrator", "--samples", "4", "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert Path(out["output"]).parts[:2] == ("runs", "certificates") and (tmp_path / out["output"]).is_file()
    assert main(["plot", str(sol)]) == 0
    assert any((tmp_path / "runs" / "double-integrator").glob("*.png"))
    before = sol.stat().st_mtime_ns
    capsys.readouterr()
    for argv in (["solve", "double-integrator", "--grid", "21", "--gamma", "0.9"],
                 ["certify", "double-integrator", "--samples", "4"], ["plot", str(sol)]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "already" in err and "--force" in err, err
    assert sol.stat().st_mtime_ns == before
    assert main(["solve", "double-integrator", "--grid", "21", "--gamma", "0.9", "--force"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grids", "runs"]


@pytest.mark.parametrize("grid", ["31x31x41x41", "31,31,41,41", "31X31X41X41"])
def test_grid_takes_the_form_file_names_use(grid):
    from hjverify.options import parse_grid

    assert parse_grid(grid) == [31, 31, 41, 41]


def test_help_answers_fast_without_torch():
    res = subprocess.run([sys.executable, "-X", "importtime", "-m", "hjverify", "solve", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0
    assert not re.search(r"\|\s+torch$", res.stderr, re.M)


def test_a_mismatch_names_the_systems_and_the_differing_parameters():
    from hjverify import Grid, get_system, solve
    from hjverify.errors import InputError
    from hjverify.evaluate.audit import check_truth
    from hjverify.systems import DoubleIntegrator, DoubleIntegratorParams

    di = get_system("double-integrator")
    sol = solve(di, Grid.for_system(di, 11), gamma=0.9, max_iterations=3)
    with pytest.raises(InputError) as info:
        check_truth(sol, get_system("cartpole"), 0.9, None, "discounted truth", allow_unconverged=True)
    assert "system 'double-integrator' against 'cartpole'" in str(info.value)
    other = DoubleIntegrator(DoubleIntegratorParams(tau=0.01))
    with pytest.raises(InputError) as info:
        check_truth(sol, other, 0.9, None, "discounted truth", allow_unconverged=True)
    msg = str(info.value)
    assert "other parameters: tau 0.05 against 0.01" in msg and "u_max" not in msg and "Params(" not in msg


def test_readme_is_for_users_and_short():
    """README is what a user needs (≤ 200 lines); the method, tables and findings live in docs/."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200, len(lines)
    for doc in ("architecture", "method", "performance", "findings", "learning"):
        assert (ROOT / "docs" / f"{doc}.md").is_file() and f"docs/{doc}.md" in "\n".join(lines), doc
