import json

import pytest

from hjverify import load_solution
from hjverify.cli import main


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_solve_json_summary_and_artifact(capsys, tmp_path):
    out_path = tmp_path / "di.npz"
    rc, out, err = run(capsys, "solve", "double-integrator", "--gamma", "1", "--grid", "41", "--out", str(out_path),
                       "--format", "json")
    assert rc == 0
    summary = json.loads(out)
    for key in ("system", "gamma", "grid_shape", "iterations", "converged", "error_bound", "safe_fraction",
                "seconds", "output"):
        assert key in summary
    assert summary["grid_shape"] == [41, 41] and summary["converged"] is True
    assert summary["error_bound"] is None  # no bound without discount
    sol = load_solution(out_path)
    assert sol.safe_fraction == pytest.approx(summary["safe_fraction"])
    assert err == ""  # no progress when not interactive


def test_solve_text_default_path(capsys, tmp_path):
    rc, out, _ = run(capsys, "solve", "double-integrator", "--grid", "21,31", "--gamma", "0.9")
    assert rc == 0 and "safe fraction" in out
    path = tmp_path / "grids" / "double-integrator_gamma0.9_21x31.npz"  # HJVERIFY_GRIDS set by conftest
    assert path.exists() and str(path) in out


def test_max_iterations_exact_and_reported(capsys, tmp_path):
    rc, out, _ = run(capsys, "solve", "double-integrator", "--grid", "31", "--max-iterations", "3",
                     "--out", str(tmp_path / "x.npz"), "--format", "json")
    s = json.loads(out)
    assert rc == 0 and s["iterations"] == 3 and s["converged"] is False


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["solve", "no-such-system"], "unknown system"),
        (["solve", "double-integrator", "--grid", "1"], "at least 2"),
        (["solve", "double-integrator", "--grid", "5,x"], "not a node count"),
        (["solve", "double-integrator", "--grid", "5,5,5"], "2 state axes"),
        (["solve", "double-integrator", "--gamma", "0"], "gamma must be in (0, 1]"),
        (["solve", "double-integrator", "--gamma", "1.01"], "(--gamma)"),
        (["solve", "double-integrator", "--gamma", "nan"], "gamma must be in (0, 1]"),
        (["solve", "double-integrator", "--max-iterations", "-1"], "max_iterations must be >= 0"),
        (["solve", "double-integrator", "--out", "/proc/forbidden/x.npz"], "(--out)"),
        (["solve", "double-integrator", "--ordering", "gauss-seidel", "--kernel", "fused"], "does not support"),
        (["solve", "double-integrator", "--kernel", "separable"], "needs a 4-D"),
        (["solve", "double-integrator", "--devices", "64"], "JAX sees"),
        (["solve", "double-integrator", "--gamma", "0.9", "--horizon", "5"], "needs gamma = 1"),
    ],
)
def test_bad_input_is_one_line_error(capsys, argv, needle):
    rc, out, err = run(capsys, *argv)
    assert rc != 0
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_unwritable_output_leaves_no_file(capsys, tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    rc, _, err = run(capsys, "solve", "double-integrator", "--out", str(target))
    assert rc == 2 and "directory" in err
    assert list(target.iterdir()) == []


def test_console_script_entry_point():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "hjverify.cli", "solve", "nope"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown system" in r.stderr
