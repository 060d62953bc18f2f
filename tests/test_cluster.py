"""The embarrassingly parallel work on a local two-worker Dask cluster gives exactly what one process gives."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hjverify.cache import DiskCache
from hjverify.certify import certify_states, sample_states
from hjverify.certify.chunks import certify_in_chunks, merge_certificates
from hjverify.cli import main
from hjverify.cluster import OnItsShare, check_address, connect, run_jobs, worker_cores
from hjverify.cores import available
from hjverify.errors import InputError
from hjverify.horizon import FOREVER
from hjverify.io import load_certificate
from hjverify.learning.experiment import run_experiment
from hjverify.learning.settings import ExperimentSettings
from hjverify.systems import get_system

pytest.importorskip("distributed")

TIMES = {"seconds", "steps_per_second", "timing"}


@pytest.fixture(scope="module")
def client():
    with connect("local:2") as c:
        assert len(c.scheduler_info()["workers"]) == 2
        yield c


def _by_state(cert):
    """Per state: verdict, refutation step, the deciding method's name and the witness."""
    names = [cert.methods[i] if i >= 0 else None for i in cert.method]
    return cert.verdict.tolist(), cert.refuted_by.tolist(), names, cert.witness_actions.tolist()


def _same(a, b):
    assert np.array_equal(a.states, b.states)
    assert np.array_equal(a.verdict, b.verdict) and np.array_equal(a.refuted_by, b.refuted_by)
    assert np.array_equal(a.witness_actions, b.witness_actions)
    assert a.methods == b.methods and np.array_equal(a.method, b.method)


@pytest.mark.parametrize("name,horizon", [("cartpole", 100), ("double-integrator", 40), ("cartpole", "inf")])
def test_a_two_worker_cluster_certifies_exactly_as_one_process(client, tmp_path, name, horizon):
    system = get_system(name)
    states = sample_states(system, 90, seed=5)
    cache = DiskCache(tmp_path)
    h = FOREVER if horizon == "inf" else horizon
    here = certify_in_chunks(system, states, h, resources=cache, chunk=25)
    there = certify_in_chunks(system, states, h, resources=cache, chunk=25, client=client)
    _same(here, there)
    assert there.info["chunks"] == {"count": 4, "sizes": [25, 25, 25, 15]}
    assert here.counts()["safe"] > 0 and here.counts()["unsafe"] > 0  # both kinds of proof went through the cluster
    if name == "cartpole":  # its verdicts depend on the state alone: chunks change nothing
        assert _by_state(here) == _by_state(certify_states(system, states, h, resources=cache))


def test_merging_keeps_the_method_names_of_every_chunk(tmp_path):
    system = get_system("cartpole")
    states = sample_states(system, 40, seed=2)
    cache = DiskCache(tmp_path)
    parts = [certify_states(system, states[:20], 60, resources=cache),
             certify_states(system, states[20:], 60, resources=cache)]
    merged = merge_certificates(parts)
    assert _by_state(merged)[:3] == tuple(a + b for a, b in zip(_by_state(parts[0])[:3], _by_state(parts[1])[:3]))
    with pytest.raises(InputError, match="different systems, horizons"):
        merge_certificates([parts[0], certify_states(system, states[:3], 61, resources=cache)])


def _untimed(x):
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k not in TIMES}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def test_the_experiment_on_a_two_worker_cluster_gives_the_single_process_numbers(client, tmp_path, monkeypatch):
    monkeypatch.setenv("HJVERIFY_GRIDS", str(tmp_path))
    settings = dict(quick=True, configs=("sac", "annealed"))
    here = run_experiment("cartpole", ExperimentSettings(**settings, workers=1))
    there = run_experiment("cartpole", ExperimentSettings(**settings, cluster="local:2"))
    a, b = (json.loads(json.dumps(_untimed(r), default=str)) for r in (here, there))
    assert a == b
    # sac's 2 runs, annealed's 2, and annealed's 2 again at the certified threshold alone
    assert [r["name"] for r in a["runs"]] == ["sac"] * 2 + ["annealed", "annealed_certified"] * 2
    assert all(r["summary"]["env_steps"] > 0 for r in a["runs"])


def test_jobs_come_back_in_order_and_errors_surface(client):
    assert run_jobs(abs, [-3, 2, -1], client) == [3, 2, 1] == run_jobs(abs, [-3, 2, -1])
    with pytest.raises(TypeError):
        run_jobs(abs, ["not a number"], client)


def _threads_seen(_job):
    import numba

    return numba.get_num_threads(), min(available(), numba.config.NUMBA_NUM_THREADS)


def test_each_job_runs_on_its_workers_share_of_the_cores_and_leaves_the_workers_as_they_were(client):
    # two one-thread workers on this host with the same cores: each job gets half of them, its loops' threads too
    listed = worker_cores(client)
    assert len(listed) == 2 and len({(h, m) for h, m, _ in listed.values()}) == 1
    assert [n for _, _, n in listed.values()] == [1, 1]
    share = max(1, available() // 2)
    seen = run_jobs(_threads_seen, range(4), client)
    assert all(a == b and b <= share for a, b in seen) and {b for _, b in seen} == {share}
    # afterwards a task of the user's own on the same workers sees what it saw before: the share was undone
    before = client.gather(client.map(_threads_seen, range(4), pure=False))
    with pytest.raises(TypeError):
        run_jobs(_threads_seen_or_fail, [0, "fail", 1], client)  # a failing job's share is undone too
    assert client.gather(client.map(_threads_seen, range(4), pure=False)) == before
    assert available() < 2 or all(b > share for _, b in before)  # so a share left behind would show


def _threads_seen_or_fail(job):
    if job == "fail":
        raise TypeError("a failing job")
    return _threads_seen(job)


def test_the_cores_a_worker_shares_are_those_of_its_host_and_mask():
    a, b = (0, 1, 2, 3), (4, 5, 6, 7)
    workers = {"tcp://h1:1": ("h1", a, 1), "tcp://h1:2": ("h1", a, 2), "tcp://h1:3": ("h1", b, 1),
               "tcp://h2:1": ("h2", a, 4), "tcp://h3:1": ("h3", None, 2)}
    share = OnItsShare(abs, workers)
    assert share.tasks_beside("tcp://h1:1", "h1", a, 1) == 3  # itself and the 2-thread worker on the same cores
    assert share.tasks_beside("tcp://h1:3", "h1", b, 1) == 1  # pinned to cores of its own: alone on them
    assert share.tasks_beside("tcp://h1:9", "h1", a, 8) == 11  # joined later: the listed ones and itself
    assert share.tasks_beside("tcp://h9:1", "h9", a, 2) == 2  # a host not listed: its own threads
    assert share.tasks_beside("tcp://h3:2", "h3", a, 1) == 3  # a listed mask unknown: the host groups them
    assert share.tasks_beside("tcp://h2:1", "h2", a, 4) == 4  # its own entry is not counted twice


@pytest.mark.parametrize("bad", ["local:0", "local", "localhost", "8786", ""])
def test_a_bad_cluster_address_names_the_accepted_forms(bad):
    with pytest.raises(InputError, match=r"local:N .* tcp://host:8786"):
        check_address(bad)
    assert check_address("local:3") == "local:3" and check_address("tcp://10.0.0.1:8786")


def test_the_certify_command_on_a_cluster_writes_the_same_certificate(tmp_path):
    out = tmp_path / "a.npz"
    assert main(["certify", "double-integrator", "--samples", "60", "--horizon", "30", "--chunk", "20", "--out",
                 str(out), "--cluster", "local:2"]) == 0
    system = get_system("double-integrator")
    _same(load_certificate(out), certify_in_chunks(system, sample_states(system, 60, 0), 30, resources=DiskCache(),
                                                   chunk=20))
