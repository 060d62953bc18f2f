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
        (["solve", "double-integrator", "--gamma", "nan"], "not a finite number"),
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
    assert rc == 2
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


def test_certify_cli_writes_a_self_describing_certificate(capsys, tmp_path):
    import numpy as np

    from hjverify.io import load_certificate

    out = tmp_path / "c.npz"
    rc, stdout, err = run(capsys, "certify", "double-integrator", "--samples", "40", "--horizon", "100",
                          "--out", str(out), "--format", "json")
    assert rc == 0 and err == ""
    s = json.loads(stdout)
    for key in ("n", "safe", "unsafe", "undecided", "horizon", "seconds"):
        assert key in s
    assert s["n"] == 40 and s["safe"] + s["unsafe"] + s["undecided"] == 40 and s["horizon"] == 100
    with np.load(out, allow_pickle=False) as z:
        assert z["states"].dtype == np.float64 and z["states"].shape == (40, 2)
        assert z["verdict"].dtype == np.int8 and z["witness_actions"].dtype == np.int16
        assert z["witness_actions"].shape == (40, 100) and z["refuted_by"].dtype == np.int32
        meta = json.loads(str(z["metadata"]))
    assert meta["format"] == "hjverify.certificate" and meta["horizon"] == 100 and meta["system"]["name"]
    back = load_certificate(out)
    assert back.counts() == {k: s[k] for k in ("n", "safe", "unsafe", "undecided")}
    states = tmp_path / "s.npy"
    np.save(states, np.array([[0.0, 0.0], [0.5, np.nan]]))
    rc, _, err = run(capsys, "certify", "double-integrator", "--states", str(states))
    assert rc == 2 and "row 1 is not finite" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run(capsys, "certify", "double-integrator", "--samples", "5", "--states", str(states))
    assert rc == 2 and "either" in err
    rc, _, err = run(capsys, "certify", "double-integrator", "--samples", "5", "--horizon", "soon")
    assert rc == 2 and "--horizon" in err


def test_validate_cli(capsys, tmp_path):
    sol = tmp_path / "di.npz"
    assert run(capsys, "solve", "double-integrator", "--gamma", "0.95", "--grid", "41", "--out", str(sol))[0] == 0
    rc, stdout, _ = run(capsys, "validate", str(sol), "--samples", "60", "--horizon", "inf", "--format", "json")
    res = json.loads(stdout)
    assert rc == 0 and res["horizon"] is None
    for part in ("positive", "nonpositive"):
        shares = [res[part][k]["share"] for k in ("certified_safe", "certified_unsafe", "undecided")]
        assert abs(sum(shares) - 1) < 1e-9 and all(0 <= lo <= hi <= 1 for lo, hi in
                                                   (res[part][k]["ci95"] for k in ("certified_safe",)))
    assert res["positive"]["n"] + res["nonpositive"]["n"] == 60
