"""The experiment's run files (hjverify.learning.runstore): an interrupted protocol continues where it stopped,
reuses only runs of the same settings, and reports what it has with --partial."""

import gzip
import json
import os
import signal
import threading
import time

import pytest

from hjverify import __version__
from hjverify.cli import main
from hjverify.errors import InputError
from hjverify.learning import experiment, runstore
from hjverify.learning.experiment import _markdown, analyse, run_experiment
from hjverify.learning.runs import code_fingerprint
from hjverify.learning.settings import ExperimentSettings
from hjverify.safeio import Terminated, interrupts_at_safe_points

SHARE_GRIDS = True  # the experiments here certify the same evaluation samples (conftest)

QUICK = dict(quick=True, workers=1, configs=("sac", "paper"))


class Interrupt(Exception):
    pass


def _counting(monkeypatch, fail_at=None):
    """Wrap the worker entry point: count its calls (config, seed), raise at call number ``fail_at``."""
    calls, real, total = [], experiment._run_one, [0]

    def run_one(args):
        calls.append((args[1], args[2]["seed"]))
        total[0] += 1
        if total[0] == fail_at:
            raise Interrupt
        return real(args)

    monkeypatch.setattr(experiment, "_run_one", run_one)
    return calls


def test_an_interrupted_experiment_continues_and_gives_the_uninterrupted_numbers(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    calls = _counting(monkeypatch, fail_at=3)
    with pytest.raises(Interrupt):
        run_experiment("cartpole", ExperimentSettings(**QUICK), runs_dir=runs)
    # seed-major order: seed 0 of every configuration first; the two runs that finished are on disk, nothing else
    assert calls == [("sac", 0), ("paper", 0), ("sac", 1)]
    assert sorted(p.name for p in runs.iterdir()) == ["paper-seed0.json.gz", "sac-seed0.json.gz"]
    calls.clear()
    resumed = run_experiment("cartpole", ExperimentSettings(**QUICK), runs_dir=runs)
    assert calls == [("sac", 1), ("paper", 1)] and resumed["reused_runs"] == 2
    assert "partial" not in resumed
    calls.clear()
    again = run_experiment("cartpole", ExperimentSettings(**QUICK), runs_dir=runs)
    assert calls == [] and again["reused_runs"] == 4
    fresh = run_experiment("cartpole", ExperimentSettings(**QUICK))  # no run files: everything trained
    assert len(calls) == 4
    strip = [json.loads(json.dumps(analyse(e), default=str)) for e in (resumed, again, fresh)]
    for a in strip:  # timings differ run to run; every learned and measured figure is the same
        for agent in a["agents"].values():
            agent.pop("steps_per_second")
    assert strip[0] == strip[1] == strip[2]


def _read(f):
    key, _, results = gzip.decompress(f.read_bytes()).partition(b"\n")
    return json.loads(key), json.loads(results)


def _write(f, key, results):
    f.write_bytes(gzip.compress((json.dumps(key) + "\n" + json.dumps(results)).encode()))


SAC = {**QUICK, "configs": ("sac",)}


def test_a_run_file_of_other_settings_is_refused_and_kept_and_partial_names_other_code(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    f = runs / "sac-seed1.json.gz"
    key, results = _read(f)
    assert key["format"] == 2 and key["code"] == code_fingerprint() and key["trainer"] == {"name": "numpy"}
    assert key["libraries"]["hjverify"] == __version__ and "torch" in key["libraries"]
    # a file written before a configuration field existed ran as that field's default does: it is reused
    drop = lambda c: {k: v for k, v in c.items() if k not in runstore.LATER_FIELDS}  # noqa: E731
    _write(f, {**key, "config": drop(key["config"])}, [{**r, "config": drop(r["config"])} for r in results])
    assert run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)["reused_runs"] == 2
    _write(f, {**key, "config": {**key["config"], "explore_nominal": "uniform"}}, results)
    with pytest.raises(InputError, match=r"config\.explore_nominal \(uniform in the file, policy now\)"):
        run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    _write(f, {**key, "config": {**key["config"], "gamma_safety": 0.5}}, results)
    before = f.read_bytes()
    calls = _counting(monkeypatch)
    with pytest.raises(InputError, match=r"sac-seed1\.json\.gz' was made with other settings \(config\.gamma_safety "
                                         r"\(0\.5 in the file, 0\.99 now\)\); choose another --out, or remove"):
        run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    assert calls == [] and f.read_bytes() == before  # nothing trained, nothing overwritten
    other = {**key, "code": "sha256:0000000000000000"}  # made by other code
    _write(f, other, results)
    with pytest.raises(InputError, match=r"other settings \(code \(sha256:0000000000000000 in the file, sha256:.*"
                                         r"\(to report it as it is: --partial\)"):
        run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    _write(f, {**key, "libraries": {**key["libraries"], "torch": "0.0"}}, results)
    with pytest.raises(InputError, match=r"other settings \(libraries\.torch \(0\.0 in the file"):
        run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    # a report of saved runs accepts runs of other code when every setting matches, and names that code
    _write(f, other, results)
    exp = run_experiment("cartpole", ExperimentSettings(**{**SAC, "partial": True}), runs_dir=runs)
    here = code_fingerprint()
    assert [m["code"] for m in exp["made_by"]["sac"]] == sorted(["sha256:0000000000000000", here])
    text = _markdown(analyse(exp), "hjverify experiment cartpole --partial")
    assert f"code `sha256:0000000000000000` (not this code, `{here}`)" in text and "**Partial" not in text
    assert f"code `{here}` (this code) with gymnasium" in text
    _write(f, {**key, "rollouts": 99}, results)  # other settings stay refused there too
    with pytest.raises(InputError, match=r"other settings \(rollouts \(99 in the file, 4 now\)\); choose"):
        run_experiment("cartpole", ExperimentSettings(**{**SAC, "partial": True}), runs_dir=runs)


def test_damaged_or_hostile_run_files_are_one_line_errors(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    f = runs / "sac-seed1.json.gz"
    key, results = _read(f)
    good = f.read_bytes()
    r0 = results[0]
    other_seed = _read(runs / "sac-seed0.json.gz")[1]
    bad_results = {
        "no results": [], "an empty result": [{}], "a result of another name": [{**r0, "name": "bogus"}],
        "the same result three times": results * 3, "another seed's results": other_seed,
        "a log that is a string": [{**r0, "log": "x"}], "an empty log": [{**r0, "log": []}],
        "a return that is a string": [{**r0, "log": [{**r0["log"][0], "return": "18"}] + r0["log"][1:]}],
        "one episode fewer": [{**r0, "log": r0["log"][1:]}],
        "no closed loop": [{**r0, "evaluation": {k: v for k, v in r0["evaluation"].items() if k != "closed_loop"}}],
        "a rate that is not a number": [{**r0, "evaluation": {**r0["evaluation"],
                                                              "false_safe": {"lower": 0, "upper": True}}}],
    }
    for res in bad_results.values():
        _write(f, key, res)
        with pytest.raises(InputError, match=r"sac-seed1\.json\.gz' is not a run file this version can read \("):
            run_experiment("cartpole", ExperimentSettings(**{**SAC, "partial": True}), runs_dir=runs)
    for raw in (gzip.compress(b"{not json"), b"not gzip at all", good[:-9], good[:12] + b"\xff" * 40 + good[52:],
                gzip.compress(b'{"key": {}}'), gzip.compress(b"[1, 2]\n[]")):
        f.write_bytes(raw)
        with pytest.raises(InputError, match="not a run file this version can read|made with other settings"):
            run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    with monkeypatch.context() as m:  # a small file that decompresses to more than the limit
        m.setattr(runstore, "MAX_BYTES", 1000)
        _write(f, key, results)
        with pytest.raises(InputError, match="more than 1000 bytes uncompressed"):
            run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)
    f.unlink()
    f.mkdir()
    with pytest.raises(InputError, match=r"sac-seed1\.json\.gz' is not a file; remove it"):
        run_experiment("cartpole", ExperimentSettings(**SAC), runs_dir=runs)


def test_the_compiled_trainer_resumes_a_configuration_whole_and_writes_only_missing_runs(tmp_path):
    runs = tmp_path / "runs"
    settings = ExperimentSettings(quick=True, workers=1, trainer="jax", configs=("sac",))
    run_experiment("cartpole", settings, runs_dir=runs)
    key = _read(runs / "sac-seed0.json.gz")[0]
    assert key["trainer"]["name"] == "jax" and key["trainer"]["program_seeds"] == [0, 1]
    assert key["trainer"]["mapping"] == "loop" and key["config"]["updates"] == "jax"
    kept = (runs / "sac-seed0.json.gz").read_bytes()
    first = _read(runs / "sac-seed1.json.gz")[1]
    (runs / "sac-seed1.json.gz").unlink()
    exp = run_experiment("cartpole", settings, runs_dir=runs)
    assert exp["reused_runs"] == 1 and (runs / "sac-seed0.json.gz").read_bytes() == kept
    again = _read(runs / "sac-seed1.json.gz")[1]  # the same program again: the same run
    for r in (first, again):
        r[0]["summary"].pop("steps_per_second"), r[0]["summary"].pop("seconds"), r[0]["summary"].pop("timing")
        for e in r[0]["log"]:
            e.pop("seconds")
    assert again == first


def _job(args):
    """A stand-in job for the worker pool: sleep, then fail or return."""
    kind, seconds = args
    time.sleep(seconds)
    if kind == "fail":
        raise RuntimeError("job failed")
    return seconds


def test_a_failed_job_or_sigterm_stops_the_workers_at_once_and_keeps_finished_results():
    kept = []
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="job failed"):
        experiment._run_jobs([("fail", 0.5), ("ok", 60)], 2, None, fn=_job)
    assert time.monotonic() - t0 < 30  # not the 60 s of the job still running
    sent = []

    def keep(i, r):  # SIGTERM once the first result is in (however long the workers took to start)
        kept.append((i, r))
        sent.append(time.monotonic())
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGTERM)).start()
        return r

    with interrupts_at_safe_points(), pytest.raises(Terminated):
        experiment._run_jobs([("ok", 0.5), ("ok", 60)], 2, None, fn=_job, on_result=keep)
    assert kept == [(0, 0.5)] and time.monotonic() - sent[0] < 20  # not the 60 s job still running


def test_partial_reports_the_finished_runs_and_says_so(tmp_path, monkeypatch, capsys):
    out = tmp_path / "exp"
    _counting(monkeypatch, fail_at=4)  # sac seeds 0 and 1 and paper seed 0 finish, paper seed 1 does not
    with pytest.raises(Interrupt):
        run_experiment("cartpole", ExperimentSettings(**QUICK), runs_dir=out / "runs")
    calls = _counting(monkeypatch)
    rc = main(["experiment", "cartpole", "--quick", "--workers", "1", "--configs", "sac,paper", "--partial",
               "--out", str(out), "--format", "json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and calls == [] and set(res["agents"]) == {"sac"} and res["reused_runs"] == 3
    text = (out / "experiment.md").read_text()
    assert "**Partial: 3 of 4 runs finished.**" in text and "filter, paper (γ 0.99, thr 0): 1 (0)" in text
    assert json.loads((out / "experiment.json").read_text())["partial"]["seeds"] == {"sac": [0, 1], "paper": [0]}
    with pytest.raises(InputError, match="no configuration has 2 finished seeds"):
        run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("paper",), "partial": True}),
                       runs_dir=out / "runs")
    with pytest.raises(InputError, match="name --out"):
        run_experiment("cartpole", ExperimentSettings(**{**QUICK, "partial": True}))
