"""Progress lines: the contraction's prediction of the remaining sweeps, silence off a terminal."""

import io
import math
import subprocess
import sys

import pytest

from hjverify import Grid, get_system, solve
from hjverify.progress import Bar, SolveProgress, enabled, sweeps_left
from hjverify.solving.solver import SolverSettings


@pytest.mark.parametrize("gamma, change, tol", [(0.9, 1.0, 1e-4), (0.99, 0.3, 1e-4), (0.999, 1e-3, 1e-6)])
def test_sweeps_left_is_the_first_k_whose_predicted_bound_meets_the_tolerance(gamma, change, tol):
    bound = gamma / (1 - gamma) * change
    k = sweeps_left(change, gamma, tol)
    assert bound * gamma**k <= tol * (1 + 1e-12)
    assert bound * gamma ** (k - 1) > tol
    assert sweeps_left(tol * (1 - gamma) / gamma / 2, gamma, tol) == 0  # already there
    assert sweeps_left(change, 1.0, tol) == 0  # no contraction, no prediction


def test_nothing_is_drawn_off_a_terminal():
    buf = io.StringIO()
    assert not enabled(buf)
    with Bar("x", total=3, stream=buf) as bar:
        bar.set(2, total=3, note="n")
    assert buf.getvalue() == ""


def test_a_solve_on_a_terminal_shows_the_bound_against_the_target_and_the_sweeps_left():
    di = get_system("double-integrator")
    settings = SolverSettings(gamma=0.9, tol=1e-6, chunk=5)
    buf = io.StringIO()
    progress = SolveProgress(settings, show=True, stream=buf)
    sol = solve(di, Grid.for_system(di, 41), settings, progress=progress)
    progress.close()
    text = buf.getvalue()
    assert "bound=" in text and "target=1e-06" in text and "left=" in text
    last = text.strip().split("\r")[-1]
    assert "left=0" in last  # the last report: the bound has met the target
    assert math.isfinite(sol.verified_bound) and sol.verified_bound <= 1e-6


def test_the_command_line_is_silent_on_stderr_when_it_is_not_a_terminal(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hjverify", "solve", "double-integrator", "--grid", "21",
                        "--out", str(tmp_path / "di.npz")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
