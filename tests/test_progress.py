"""Progress lines: the contraction's prediction of the remaining sweeps, silence off a terminal."""

import io
import json
import math
import os
import subprocess
import sys

import pytest

from hjverify import Grid, get_system, progress, solve
from hjverify.progress import Bar, SolveProgress, enabled, mode, set_mode, sweeps_left
from hjverify.solving.solver import SolverSettings


@pytest.mark.parametrize("gamma, change, tol", [(0.9, 1.0, 1e-4), (0.99, 0.3, 1e-4), (0.999, 1e-3, 1e-6)])
def test_sweeps_left_is_the_first_k_whose_predicted_bound_meets_the_tolerance(gamma, change, tol):
    bound = gamma / (1 - gamma) * change
    k = sweeps_left(change, gamma, tol)
    assert bound * gamma**k <= tol * (1 + 1e-12)
    assert bound * gamma ** (k - 1) > tol
    assert sweeps_left(tol * (1 - gamma) / gamma / 2, gamma, tol) == 0  # already there
    assert sweeps_left(change, 1.0, tol) == 0  # no contraction, no prediction


def test_nothing_is_drawn_with_progress_off():
    buf = io.StringIO()
    set_mode("none")
    try:
        assert not enabled(buf)
        with Bar("x", total=3, stream=buf) as bar:
            bar.set(2, total=3, note="n")
        assert buf.getvalue() == ""
    finally:
        set_mode(None)


def test_off_a_terminal_progress_is_plain_lines_at_most_every_ten_seconds(monkeypatch):
    monkeypatch.setenv("HJVERIFY_PROGRESS", "auto")
    buf = io.StringIO()
    assert mode(buf) == "plain"
    clock = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    with Bar("certify", total=100, unit="state", stream=buf) as bar:
        for k in range(100):
            clock[0] += 0.5  # 50 s of work in all
            bar.set(k + 1, undecided=100 - k)
    lines = buf.getvalue().splitlines()
    assert 4 <= len(lines) <= 5 and all(line.startswith("hjverify: certify: ") for line in lines), lines
    assert "20/100 states, undecided 81" in lines[0]


def test_a_command_off_a_terminal_says_each_stage_on_stderr_and_keeps_stdout_clean(tmp_path):
    env = {**os.environ, "HJVERIFY_PROGRESS": "auto", "HJVERIFY_GRIDS": str(tmp_path / "g")}
    res = subprocess.run([sys.executable, "-m", "hjverify", "solve", "double-integrator", "--grid", "21",
                          "--format", "json", "--out", str(tmp_path / "s.npz")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "hjverify: solve (at " in res.stderr and "hjverify: save (at " in res.stderr
    data = json.loads(res.stdout)  # stdout is the JSON alone
    assert set(data["timing"]) == {"solve", "save", "total"}
    # each figure is rounded to the millisecond, so the stages may sum to at most 1.5 ms over the total
    assert data["timing"]["total"] >= data["timing"]["solve"] + data["timing"]["save"] - 0.0015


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


def test_a_cache_reports_how_far_a_certificate_it_computes_is(tmp_path):
    from hjverify import DiskCache

    heard = []
    cache = DiskCache(tmp_path, certify_progress=lambda done, total, stage: heard.append((done, total, stage)))
    cert = cache.certified_sample(get_system("double-integrator"), 40, seed=1)
    assert heard and all(total == 40 and 0 <= done <= 40 for done, total, _ in heard)
    assert heard[-1][0] == 40 - int((cert.verdict == 0).sum())
    heard.clear()
    cache.certified_sample(get_system("double-integrator"), 40, seed=1)  # cached: nothing to report
    assert heard == []
