"""How many threads hjverify's parallel work uses, so that it never fights itself for cores.

numba runs a ``prange`` loop on a team of threads (one per core by default; ``NUMBA_NUM_THREADS`` sets the
most). Its OpenMP threads wait for work by spinning, so when more runnable threads than cores want a core —
two processes each with a team of one per core, or a busy machine — a loop of little work waits on threads that
are not running, and small loops run slower by orders of magnitude: 141 sweeps of a 225-node grid took 10.8–24.2 s
on a team of two beside two busy processes on two cores, 0.02–0.03 s on one thread (docs/performance.md). Three
rules:

* :func:`serial_below` — a loop over fewer than :data:`SERIAL_BELOW` items runs on the calling thread alone (at
  225 nodes a sweep was as fast on one thread as on the team when the cores were free);
* :func:`share_cores` — a process that is one of ``workers`` running side by side (the experiment's training
  processes, ``--workers``) gives its certification threads and the calling thread's loops ``cores // workers``
  (the pool's tasks run on that thread), for the rest of the process's life;
* :func:`cores_shared` — the same for the calling thread, within a block, restored on the way out (exceptions
  too): each job on a Dask cluster (``--cluster``) runs inside it with its worker's share (:mod:`hjverify.cluster`),
  which leaves a user's own client and workers as they were.

They change numba's setting for the calling thread only (``numba.set_num_threads``), never its maximum;
:func:`available` is what certification's thread pool (:mod:`hjverify.certify.threads`) sizes itself by. A share
is always of the whole (the affinity mask and ``$HJVERIFY_THREADS``), never of another share.
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager

#: loops over fewer items than this run on one thread (a judgement between the 225-node grid measured and the
#: default grids, 40,401 nodes and more, which keep their teams)
SERIAL_BELOW = 4096

_SHARE: list[int | None] = [None]  # set by share_cores: this process is one of several side by side
_LOCAL = threading.local()  # .share, set by cores_shared: this thread's block is one of several side by side


def affinity() -> tuple[int, ...] | None:
    """The cores this process may run on (its affinity mask, sorted), or None where the platform has none."""
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return None


def _whole() -> int:
    """This process's cores: its affinity mask (where the platform has one), at most ``$HJVERIFY_THREADS``."""
    mask = affinity()
    n = len(mask) if mask is not None else os.cpu_count() or 1
    cap = os.environ.get("HJVERIFY_THREADS", "")
    if cap.isascii() and cap.isdigit():  # "0" means one; anything but digits is ignored
        n = min(n, int(cap))
    return max(1, n)


def available() -> int:
    """Cores this process's parallel work may use: its affinity mask (where the platform has one), at most
    ``$HJVERIFY_THREADS``, and at most its share once :func:`share_cores` has said it is one of several (or, in
    the calling thread, :func:`cores_shared`, which takes precedence)."""
    share = getattr(_LOCAL, "share", None)
    share = _SHARE[0] if share is None else share
    whole = _whole()
    return whole if share is None else max(1, min(whole, share))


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


def _share_of(workers: int) -> int:
    return max(1, _whole() // max(1, int(workers)))


def share_cores(workers: int) -> int:
    """Declare this process one of ``workers`` side by side: its parallel work (certification's thread pool,
    :func:`available`) and this thread's compiled loops take ``max(1, cores // workers)`` threads (the loops at
    most numba's maximum), from now on. Returns the share."""
    import numba

    _SHARE[0] = share = _share_of(workers)  # one assignment: another thread never sees a half-made share
    numba.set_num_threads(min(share, numba.config.NUMBA_NUM_THREADS))
    return share


@contextmanager
def cores_shared(workers: int):
    """Within the block, the calling thread is one of ``workers`` side by side: its parallel work and compiled
    loops take ``max(1, cores // workers)`` threads (yielded); the thread's previous share and numba setting come
    back on exit, an exception's too. Other threads and the rest of the process are not touched."""
    import numba

    share = _share_of(workers)
    old_share, old_threads = getattr(_LOCAL, "share", None), numba.get_num_threads()
    _LOCAL.share = share
    numba.set_num_threads(min(share, numba.config.NUMBA_NUM_THREADS))
    try:
        yield share
    finally:
        _LOCAL.share = old_share
        numba.set_num_threads(old_threads)


__all__ = ["SERIAL_BELOW", "affinity", "available", "cores_shared", "serial_below", "share_cores"]
