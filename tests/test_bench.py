"""``hjverify bench --targets`` / ``--gpu``: the reference path certifies the same, and the tables say what ran."""

from __future__ import annotations

import pytest

from hjverify.bench.sweeps import run_bench
from hjverify.bench.targets import audit_by_stage, certify_before_after, format_targets
from hjverify.certify.threads import fast, reference_path, workers


def test_the_reference_path_certifies_exactly_what_the_default_path_does():
    with reference_path():
        assert not fast() and workers() == 1
    assert fast()
    rows = certify_before_after(40, sets=(("cartpole", 200), ("double-integrator", 60)))
    assert [r["identical"] for r in rows] == [True, True]
    assert all(r["safe"] + r["unsafe"] + r["undecided"] == 40 and r["states_per_second"] > 0 for r in rows)
    text = format_targets({"certify": rows, "audit": audit_by_stage("/nonexistent.safetensors"),
                           "sweep": run_bench(["double-integrator"], quick=True)})
    assert "| cartpole | 200 | 40 |" in text and "| yes |" in text and "skipped: the checkpoint is not here" in text
    assert "| double-integrator | 201x201 |" in text


@pytest.mark.slow
def test_the_device_table_runs_here_and_says_on_which_device(capsys):
    from hjverify.cli import main

    assert main(["bench", "--gpu"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("device: ") and "## Sweeps" in out and "## Training" in out
