"""How many threads hjverify's parallel work uses, so that it never fights itself for cores.

numba runs a ``prange`` loop on a team of threads (one per core by default; ``NUMBA_NUM_THREADS`` sets the
most). Its OpenMP threads wait for work by spinning, so when more runnable threads than cores want a core —
two processes each with a team of one per core, or a busy machine — a loop of little work waits on threads that
are not running, and small loops run slower by orders of magnitude: 141 sweeps of a 225-node grid took 10.8–24.2 s
on a team of two beside two busy processes on two cores, 0.02–0.03 s on one thread (docs/performance.md). Two
rules:

* :func:`serial_below` — a loop over fewer than :data:`SERIAL_BELOW` items runs on the calling thread alone (at
  225 nodes a sweep was as fast on one thread as on the team when the cores were free);
* :func:`share_cores` — a process that is one of ``workers`` running side by side (the experiment's training
  processes, ``--workers``) gives its certification threads and the calling thread's loops ``cores // workers``
  (the pool's tasks run on that thread); on a Dask cluster (``--cluster``) each job declares its worker's share
  of its host (:mod:`hjverify.cluster`).

Both change numba's setting for the calling thread only (``numba.set_num_threads``), never its maximum;
:func:`available` is what certification's thread pool (:mod:`hjverify.certify.threads`) sizes itself by.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

#: loops over fewer items than this run on one thread (a judgement between the 225-node grid measured and the
#: default grids, 40,401 nodes and more, which keep their teams)
SERIAL_BELOW = 4096

_SHARE: list[int | None] = [None]  # set by share_cores: this process is one of several side by side


def available() -> int:
    """Cores this process's parallel work may use: its affinity mask (where the platform has one), at most
    ``$HJVERIFY_THREADS``, and at most its share once :func:`share_cores` has said it is one of several."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    cap = os.environ.get("HJVERIFY_THREADS", "")
    if cap.isascii() and cap.isdigit():  # "0" means one; anything but digits is ignored
        n = min(n, int(cap))
    if _SHARE[0] is not None:
        n = min(n, _SHARE[0])
    return max(1, n)


@contextmanager
def serial_below(n: int, limit: int | None = None):
    """Run the compiled loops inside on the calling thread alone when ``n < limit`` (default
    :data:`SERIAL_BELOW`); otherwise as they are."""
    if n >= (SERIAL_BELOW if limit is None else limit):
        yield
        return
    import numba

    old = numba.get_num_threads()
    if old == 1:
        yield
        return
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(old)


def share_cores(workers: int) -> int:
    """Declare this process one of ``workers`` side by side: its parallel work (certification's thread pool,
    :func:`available`) and this thread's compiled loops take ``max(1, cores // workers)`` threads (the loops at
    most numba's maximum). Returns the share."""
    import numba

    _SHARE[0] = None
    _SHARE[0] = max(1, available() // max(1, int(workers)))
    numba.set_num_threads(min(_SHARE[0], numba.config.NUMBA_NUM_THREADS))
    return _SHARE[0]


__all__ = ["SERIAL_BELOW", "available", "serial_below", "share_cores"]
