"""Independent per-state work on every core: compiled stages that release the GIL, run in a thread pool.

:func:`threaded` maps a function over items on ``workers()`` threads and returns the results in the items'
order, so a stage's verdicts do not depend on the number of threads. ``stop()`` is polled while waiting (the
ledger's time limit, which also raises on Ctrl-C / SIGTERM); work not yet started is then dropped, and what has
finished is returned.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

from ..cores import available

_REFERENCE = [False]


@contextlib.contextmanager
def reference_path():
    """Within it, certification takes its reference path: one thread, no compiled CartPole rollouts and plans,
    the pole-grid abstraction run to the end (the same certificates, slower: what ``hjverify bench --targets``
    compares against)."""
    _REFERENCE[0] = True
    try:
        yield
    finally:
        _REFERENCE[0] = False


def fast() -> bool:
    """False inside :func:`reference_path`."""
    return not _REFERENCE[0]


def workers() -> int:
    """Threads for per-state work: the cores this process may use (:func:`hjverify.cores.available`:
    ``$HJVERIFY_THREADS`` caps them, and so does a share of them; one on the reference path)."""
    if _REFERENCE[0]:
        return 1
    return available()


def threaded(fn: Callable, items: Iterable, stop: Callable[[], bool], n_workers: int | None = None):
    """``(items done, results)`` of ``fn`` over ``items`` in their order, as far as ``stop()`` allowed (checked
    before each item is started, as a serial loop would)."""
    items = list(items)
    n_workers = n_workers or workers()
    if n_workers == 1 or len(items) < 2:
        done, out = [], []
        for it in items:
            if stop():
                break
            done.append(it)
            out.append(fn(it))
        return done, out
    results: dict = {}
    with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="hjverify-certify") as pool:
        pending, nxt, stopped = {}, 0, False
        try:
            while nxt < len(items) or pending:
                while not stopped and nxt < len(items) and len(pending) < 2 * n_workers:
                    if stop():
                        stopped = True
                        break
                    pending[pool.submit(fn, items[nxt])] = nxt
                    nxt += 1
                finished, _ = wait(pending, timeout=0.05, return_when=FIRST_COMPLETED)
                for f in finished:
                    results[pending.pop(f)] = f.result()
                if stopped and not pending:
                    break
        except BaseException:
            for f in pending:
                f.cancel()
            raise
    order = sorted(results)
    return [items[k] for k in order], [results[k] for k in order]


__all__ = ["threaded", "workers"]
