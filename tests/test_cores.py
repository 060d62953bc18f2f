"""The compiled loops' threads: small loops on one, side-by-side processes on their share, and the same numbers."""

import signal
import threading

import numba
import numpy as np
import pytest

import hjverify.cores
from hjverify import Grid, get_system, solve
from hjverify.certify.threads import workers
from hjverify.certify.viability import Cells, viability_kernel
from hjverify.cores import SERIAL_BELOW, available, cores_shared, serial_below, share_cores

TEAM = numba.config.NUMBA_NUM_THREADS >= 2 and available() >= 2
needs_team = pytest.mark.skipif(not TEAM, reason="one core or one numba thread here: nothing to tell apart")


@pytest.fixture
def restore_threads(monkeypatch):
    old = numba.get_num_threads()
    monkeypatch.setattr(hjverify.cores, "_SHARE", [None])  # a share declared here stays in this test
    monkeypatch.delenv("HJVERIFY_THREADS", raising=False)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    yield
    numba.set_num_threads(old)


@pytest.fixture
def threads_seen(monkeypatch):
    """Every numba.set_num_threads call, in order (the real one still runs)."""
    seen, real = [], numba.set_num_threads
    monkeypatch.setattr(numba, "set_num_threads", lambda n: (seen.append(n), real(n))[1])
    return seen


@needs_team
def test_serial_below_runs_small_loops_on_one_thread_and_restores(restore_threads):
    top = numba.get_num_threads()
    with serial_below(SERIAL_BELOW - 1):
        assert numba.get_num_threads() == 1
        with serial_below(3):  # nested: still one, and the outer block restores
            assert numba.get_num_threads() == 1
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == top
    with serial_below(SERIAL_BELOW):
        assert numba.get_num_threads() == top
    with pytest.raises(KeyError), serial_below(10):
        raise KeyError  # restored on the way out of an exception too
    assert numba.get_num_threads() == top


@needs_team
def test_share_cores_gives_each_worker_its_share(restore_threads, monkeypatch):
    whole = available()
    for n in (1, 2, 3, 64):
        share = share_cores(n)
        assert share == max(1, whole // n) == available() == workers()  # certification's pool too
        assert numba.get_num_threads() == min(share, numba.config.NUMBA_NUM_THREADS)
        assert share_cores(n) == share  # declaring it again is not a share of the share
    assert share_cores(2) < whole
    hjverify.cores._SHARE[0] = None
    monkeypatch.setenv("HJVERIFY_THREADS", "1")
    assert available() == workers() == 1
    monkeypatch.setenv("HJVERIFY_THREADS", "0")  # as before: one thread
    assert available() == 1
    for junk in ("many", "-1", " 2", "\u00b2"):  # not a count: ignored, never an error
        monkeypatch.setenv("HJVERIFY_THREADS", junk)
        assert available() == whole


@needs_team
def test_a_share_within_a_block_is_this_threads_and_is_undone(restore_threads):
    whole, top = available(), numba.get_num_threads()
    seen = {}

    def other():  # another thread, while the block is open: the whole, as before
        seen["other"] = available(), numba.get_num_threads()

    with cores_shared(2) as share:
        assert share == max(1, whole // 2) == available() == workers() < whole
        assert numba.get_num_threads() == min(share, numba.config.NUMBA_NUM_THREADS)
        t = threading.Thread(target=other)
        t.start()
        t.join()
        with cores_shared(1) as inner:  # nested: a share of the whole, not of the share; then the outer one again
            assert inner == whole == available()
        assert available() == share
    assert seen["other"] == (whole, numba.config.NUMBA_NUM_THREADS)
    assert available() == whole and numba.get_num_threads() == top and hjverify.cores._SHARE[0] is None
    with pytest.raises(KeyError), cores_shared(64):
        assert available() == 1
        raise KeyError  # undone on the way out of an exception too
    assert available() == whole and numba.get_num_threads() == top
    share_cores(2)  # the process's share, then a block's: the block's holds inside it, the process's after
    with cores_shared(1):
        assert available() == whole
    assert available() == max(1, whole // 2)


def _threads_in_worker(_job):
    return numba.get_num_threads(), available(), signal.getsignal(signal.SIGINT) == signal.SIG_IGN


@needs_team
def test_the_experiments_worker_processes_take_their_share():
    from hjverify.learning.experiment import _run_jobs

    whole = available()
    out = _run_jobs([0, 1], 2, None, fn=_threads_in_worker)
    share = max(1, whole // 2)
    assert out == [(min(share, numba.config.NUMBA_NUM_THREADS), share, True)] * 2


CASES = [("double-integrator", (41, 61), "cpu-gather", "jacobi"), ("kart", (9, 7, 5), "cpu-gather", "gauss-seidel"),
         ("cartpole", (5, 5, 7, 7), "cpu-separable", "jacobi"), ("cartpole", (5, 5, 7, 7), "cpu-separable",
                                                                  "gauss-seidel")]


@needs_team
@pytest.mark.parametrize("name, nodes, kernel, ordering", CASES)
def test_a_small_grid_sweeps_on_one_thread_to_the_teams_values(monkeypatch, restore_threads, threads_seen, name,
                                                               nodes, kernel, ordering):
    """Every sweep of a grid under the limit runs on one thread (both kernels, both orderings, and the float64
    check), and gives the values the team gives the same grid: bit-equal, since each node's update does not
    depend on how the nodes are split."""
    system = get_system(name)
    grid = Grid.for_system(system, nodes)
    assert grid.size < SERIAL_BELOW
    serial = solve(system, grid, gamma=0.95, kernel=kernel, ordering=ordering)
    assert serial.kernel == kernel and serial.iterations > 10
    pairs = list(zip(threads_seen[::2], threads_seen[1::2]))
    assert len(pairs) >= serial.iterations and all(p == (1, numba.config.NUMBA_NUM_THREADS) for p in pairs)
    threads_seen.clear()
    monkeypatch.setattr(hjverify.cores, "SERIAL_BELOW", 0)
    team = solve(system, grid, gamma=0.95, kernel=kernel, ordering=ordering)
    assert not threads_seen
    assert serial.iterations == team.iterations
    np.testing.assert_array_equal(serial.values, team.values)


@needs_team
def test_a_few_boxes_are_counted_on_one_thread(restore_threads, threads_seen):
    system = get_system("double-integrator")
    small = viability_kernel(system, Cells.for_system(system, (12, 20)), horizon=5)
    assert threads_seen and set(threads_seen[::2]) == {1}
    threads_seen.clear()
    hjverify.cores.SERIAL_BELOW, old = 0, hjverify.cores.SERIAL_BELOW
    try:
        team = viability_kernel(system, Cells.for_system(system, (12, 20)), horizon=5)
    finally:
        hjverify.cores.SERIAL_BELOW = old
    assert not threads_seen
    for name in ("inner_level", "inner_action", "outer_removed"):
        np.testing.assert_array_equal(getattr(small, name), getattr(team, name))
    assert (small.inner_level > 0).any() and (small.outer_removed < np.iinfo(np.int32).max).any()
