"""Beyond one machine: independent jobs on a Dask distributed cluster (the optional ``distributed`` extra).

The embarrassingly parallel work — certifying a large sample in chunks, the experiment's seeds × configurations —
is a list of independent jobs; :func:`run_jobs` runs them in this process or on a cluster and returns the results
in the jobs' order, so a cluster gives exactly what one process gives. Dask rather than Ray: it installs as pure
Python wheels, starts a local cluster of plain processes in a second, pickles numpy arrays without copies, and
connects to the schedulers that HPC sites already run (``dask-jobqueue``, ``dask-mpi``); nothing here needs
Ray's actors or object store. The sharded *solve* stays on ``jax.distributed`` (:mod:`hjverify.solving.distributed`).

``address`` (what ``--cluster`` takes):

* ``local:N`` — a local cluster of ``N`` worker processes, one thread each, started and closed around the work;
* ``tcp://host:port`` (or any address Dask's ``Client`` accepts) — a running scheduler. Its workers must be able
  to import hjverify (and a user's system module) and should share the cache folder (``$HJVERIFY_GRIDS``), or they
  compute what they need themselves.

On a cluster each job runs on its worker's share of the cores it shares with other workers
(:func:`hjverify.cores.cores_shared`, undone when the job ends, so a user's own client and workers are left as
they were): the cores of the worker's process (its affinity mask) divided by the task threads of the workers on
the same host with the same mask, as :func:`worker_cores` listed them when the jobs were sent, its own threads
included (a worker that joined later counts itself). Several workers per host would otherwise each run a team of
threads per core and spin against each other; workers pinned to cores of their own (a batch system's slices)
are each alone on theirs and keep them. Masks that overlap without being equal count as separate; where the
workers' masks cannot be read, the host alone groups them.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import re
from collections.abc import Callable, Iterator, Sequence

from .cores import affinity, cores_shared
from .errors import InputError

INSTALL = 'pip install "hjverify[distributed]" (or: pip install "dask[distributed]")'


def check_address(address: str) -> str:
    """``address`` if it is ``local:N`` (N ≥ 1) or a scheduler address; else an InputError naming the forms."""
    a = str(address).strip()
    m = re.fullmatch(r"local:(\d+)", a)
    if m and int(m.group(1)) >= 1:
        return a
    if re.fullmatch(r"(tcp|tls|ucx|inproc|ws|wss)://\S+", a):
        return a
    raise InputError(f"cluster address {address!r} is neither local:N (N >= 1 worker processes) nor a scheduler "
                     "address such as tcp://host:8786", param="cluster")


def address_option(text: str) -> str:
    """``--cluster``'s parser: :func:`check_address`, its message as a usage error."""
    try:
        return check_address(text)
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _dask():
    try:
        import distributed
    except ImportError:
        raise InputError(f"--cluster needs Dask distributed, which is not installed: {INSTALL}",
                         param="cluster") from None
    return distributed


@contextlib.contextmanager
def connect(address: str) -> Iterator[object]:
    """A ``distributed.Client`` for ``address`` (see the module docstring), closed on exit (a local cluster with
    it)."""
    address = check_address(address)
    distributed = _dask()
    if address.startswith("local:"):
        n = int(address.split(":", 1)[1])
        with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                      silence_logs=logging.ERROR) as lc, distributed.Client(lc) as client:
            yield client
    else:
        with distributed.Client(address) as client:
            yield client


def _host(address: str) -> str:
    from distributed.comm import get_address_host

    return get_address_host(address)


def worker_cores(client) -> dict[str, tuple[str, tuple[int, ...] | None, int]]:
    """``{worker address: (host, affinity mask or None, task threads)}`` for the cluster's workers now (every
    one, whatever the scheduler's listing limits)."""
    nthreads = client.nthreads()
    try:
        masks = client.run(affinity)
    except (OSError, TimeoutError):  # a worker gone meanwhile (a closed connection): the hosts alone group them
        masks = {}
    return {a: (_host(a), masks.get(a), max(1, int(n))) for a, n in nthreads.items()}


class OnItsShare:
    """``fn`` run on a cluster worker within its share of the cores it shares with the other workers listed in
    ``workers`` (:func:`worker_cores`); picklable."""

    def __init__(self, fn: Callable, workers: dict):
        self.fn, self.workers = fn, dict(workers)

    def tasks_beside(self, address: str, host: str, mask, own: int) -> int:
        """Task threads that run on the cores of the worker at ``address`` (on ``host``, affinity ``mask``,
        ``own`` threads): its own and those of the other listed workers on that host with the same mask (any
        on the host where a listed mask is unknown)."""
        return own + sum(n for a, (h, m, n) in self.workers.items()
                         if a != address and h == host and (m is None or mask is None or m == mask))

    def __call__(self, job):
        from distributed import get_worker

        worker = get_worker()
        own = getattr(getattr(worker, "state", None), "nthreads", None) or getattr(worker, "nthreads", 1)
        n = self.tasks_beside(worker.address, _host(worker.address), affinity(), max(1, int(own)))
        with cores_shared(n):
            return self.fn(job)


def run_jobs(fn: Callable, jobs: Sequence, client=None, progress: Callable[[int, int], None] | None = None,
             on_result: Callable | None = None) -> list:
    """``[fn(j) for j in jobs]``, in order: in this process (``client`` None) or as tasks on a Dask ``client``
    (``fn`` and the jobs are pickled to the workers, each job run on its worker's share of the cores).
    ``progress(done, total)`` after each finished job; with ``on_result``, job ``i``'s result is
    ``on_result(i, fn(jobs[i]))``, called as each finishes (to save it). A job's exception is raised here; the
    other tasks are cancelled."""
    jobs = list(jobs)
    keep = on_result or (lambda i, r: r)
    if client is None:
        out = []
        for i, j in enumerate(jobs):
            out.append(keep(i, fn(j)))
            if progress:
                progress(len(out), len(jobs))
        return out
    distributed = _dask()
    futures = client.map(OnItsShare(fn, worker_cores(client)), jobs, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    out: list = [None] * len(jobs)
    try:
        for done, fut in enumerate(distributed.as_completed(futures), 1):
            out[index[fut.key]] = keep(index[fut.key], fut.result())
            if progress:
                progress(done, len(jobs))
    finally:
        client.cancel(futures)
    return out


__all__ = ["INSTALL", "OnItsShare", "address_option", "check_address", "connect", "run_jobs", "worker_cores"]
