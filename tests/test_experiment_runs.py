"""The experiment's run files (hjverify.learning.runstore): an interrupted protocol continues where it stopped,
reuses only runs of the same settings, and reports what it has with --partial."""

import gzip
import json

import pytest

from hjverify.cli import main
from hjverify.errors import InputError
from hjverify.learning import experiment
from hjverify import __version__
from hjverify.learning.experiment import _markdown, analyse, run_experiment
from hjverify.learning.runs import code_fingerprint
from hjverify.learning.settings import ExperimentSettings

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


def test_a_run_file_of_other_settings_or_unreadable_is_refused_and_kept(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",)}), runs_dir=runs)
    f = runs / "sac-seed1.json.gz"
    data = json.loads(gzip.decompress(f.read_bytes()))
    data["key"]["config"]["gamma_safety"] = 0.5
    f.write_bytes(gzip.compress(json.dumps(data).encode()))
    before = f.read_bytes()
    calls = _counting(monkeypatch)
    with pytest.raises(InputError, match=r"sac-seed1\.json\.gz' was made with other settings \(config\.gamma_safety "
                                         r"\(0\.5 in the file, 0\.99 now\)\).*remove the file"):
        run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",)}), runs_dir=runs)
    assert calls == [] and f.read_bytes() == before  # nothing trained, nothing overwritten
    data["key"]["config"]["gamma_safety"] = 0.99
    data["key"]["code"] = "sha256:0000000000000000"  # made by other training or evaluation code
    f.write_bytes(gzip.compress(json.dumps(data).encode()))
    with pytest.raises(InputError, match=r"other settings \(code \(sha256:0000000000000000 in the file, sha256:.*"
                                         r"\(reporting them with this code: --partial\)"):
        run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",)}), runs_dir=runs)
    # a report of saved runs accepts runs of other code when every setting matches, and names that code
    exp = run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",), "partial": True}),
                         runs_dir=runs)
    here = code_fingerprint()
    assert exp["made_by"] == sorted([{"hjverify": __version__, "code": "sha256:0000000000000000"},
                                     {"hjverify": __version__, "code": here}], key=lambda m: m["code"])
    text = _markdown(analyse(exp), "hjverify experiment cartpole --partial")
    assert f"code `sha256:0000000000000000` (not this code, `{here}`)" in text and "**Partial" not in text
    data["key"]["code"], data["key"]["rollouts"] = here, 99  # other settings stay refused there too
    f.write_bytes(gzip.compress(json.dumps(data).encode()))
    with pytest.raises(InputError, match=r"other settings \(rollouts \(99 in the file, 4 now\)\); choose"):
        run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",), "partial": True}),
                       runs_dir=runs)
    good = gzip.compress(json.dumps(data).encode())
    for bad in (gzip.compress(b"{not json"), b"not gzip at all", good[:-9], good[:12] + b"\xff" * 40 + good[52:], gzip.compress(b'{"key": {}}'),
                gzip.compress(json.dumps({**data, "results": "x"}).encode())):
        f.write_bytes(bad)
        with pytest.raises(InputError, match="not a run file this version can read"):
            run_experiment("cartpole", ExperimentSettings(**{**QUICK, "configs": ("sac",)}), runs_dir=runs)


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
