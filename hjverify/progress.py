"""Progress a person can read on long work, on stderr only: a bar on a terminal, plain lines elsewhere.

The library never prints; its long functions take a ``progress`` callback (and :class:`Stages`, which times the
stages of a command). The command line builds these reporters. The mode (``--progress``, default from
``$HJVERIFY_PROGRESS``, else ``auto``): ``bar`` draws one updating tqdm line; ``plain`` prints a line when a
stage starts and at most one line per :data:`PLAIN_EVERY` seconds of long work (a pipe, ``| tee``, CI); ``none``
prints nothing; ``auto`` is ``bar`` on a terminal and ``plain`` otherwise.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time

MODES = ("auto", "bar", "plain", "none")
PLAIN_EVERY = 10.0  #: seconds between plain progress lines of one piece of long work
_mode = {"value": None}


def set_mode(mode: str | None) -> None:
    """Set the progress mode for this process (``None``: back to ``$HJVERIFY_PROGRESS`` or ``auto``)."""
    if mode is not None and mode not in MODES:
        raise ValueError(f"progress mode {mode!r} is not one of {', '.join(MODES)}")
    _mode["value"] = mode


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or unusual streams
        return False


def mode(stream=None) -> str:
    """The progress mode in force, ``auto`` resolved: ``bar``, ``plain`` or ``none``."""
    m = _mode["value"] or os.environ.get("HJVERIFY_PROGRESS", "auto")
    m = m if m in MODES else "auto"
    if m == "auto":
        return "bar" if _isatty(stream or sys.stderr) else "plain"
    return m


def enabled(stream=None) -> bool:
    """Whether any progress is shown (a bar or plain lines)."""
    return mode(stream) != "none"


def say(text: str, stream=None) -> None:
    """One plain progress line on stderr, unless progress is off."""
    if enabled(stream):
        print(f"hjverify: {text}", file=stream or sys.stderr, flush=True)


class Stages:
    """Wall time by stage: ``with stages("certify"): ...``; each stage is announced (a plain line) as it starts.
    :meth:`timing` gives ``{stage: seconds, ..., "total": seconds since creation}``."""

    def __init__(self, announce: bool = True):
        self.t0 = time.perf_counter()
        self.seconds: dict[str, float] = {}
        self.announce = announce

    @contextlib.contextmanager
    def __call__(self, name: str):
        if self.announce:
            say(f"{name} (at {time.perf_counter() - self.t0:.1f} s)")
        t = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t

    def add(self, other: dict) -> None:
        """Merge stage times measured elsewhere (a library result's own ``timing``)."""
        for k, v in other.items():
            if k != "total":
                self.seconds[k] = self.seconds.get(k, 0.0) + float(v)

    def timing(self) -> dict:
        return {**{k: round(v, 3) for k, v in self.seconds.items()},
                "total": round(time.perf_counter() - self.t0, 3)}


class Bar:
    """A tqdm line (mode ``bar``), a plain line at most every :data:`PLAIN_EVERY` seconds (``plain``), or
    nothing, at no cost (``none``); usable as a context manager. ``show`` forces the bar on or off."""

    def __init__(self, desc: str, total: float | None = None, unit: str = "it", show: bool | None = None,
                 stream=None):
        m = mode(stream) if show is None else ("bar" if show else "none")
        self.show = m != "none"
        self.desc, self.unit, self.total, self.stream = desc, unit, total, stream or sys.stderr
        self._bar, self._plain, self._last = None, m == "plain", time.monotonic()
        if m == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True,
                             leave=True, mininterval=0.2)

    def _line(self, done, postfix) -> None:
        now = time.monotonic()
        if now - self._last < PLAIN_EVERY:
            return
        self._last = now
        of = f"/{self.total:g}" if self.total else ""
        extra = "".join(f", {k} {v}" for k, v in postfix.items())
        print(f"hjverify: {self.desc}: {done:g}{of} {self.unit}s{extra}", file=self.stream, flush=True)

    def set(self, done: float, total: float | None = None, **postfix) -> None:
        """Absolute position ``done`` (of ``total``, which may change as estimates improve)."""
        if total is not None:
            self.total = total
        if self._plain:
            self._line(done, postfix)
        if self._bar is None:
            return
        if total is not None:
            self._bar.total = total
        self._bar.n = done
        if postfix:
            self._bar.set_postfix(postfix, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class CertifyLines:
    """``(done, total, stage)`` from a cache's certification, as a progress bar (or plain lines) per total."""

    def __init__(self):
        self.bar, self.total = None, None

    def __call__(self, done: int, total: int, stage: str) -> None:
        if self.bar is None or total != self.total:
            self.close()
            self.bar, self.total = Bar("certify", total=total, unit="state"), total
        self.bar.set(done, stage=stage)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def announce_compute(path) -> None:
    """A cache's ``on_compute``: say on stderr that a result is not cached and is being computed."""
    if enabled():
        print(f"hjverify: no cached result at {path}; computing it now", file=sys.stderr)


def sweeps_left(change: float, gamma: float, tol: float) -> int:
    """Sweeps the contraction predicts until the a-posteriori bound ``γ/(1−γ)·change`` reaches ``tol``:
    the change shrinks by at least γ per sweep, so about ``log(tol / bound) / log γ`` more."""
    if not (0.0 < gamma < 1.0) or change <= 0.0:
        return 0
    bound = gamma / (1.0 - gamma) * change
    if bound <= tol:
        return 0
    return int(math.ceil(math.log(tol / bound) / math.log(gamma)))


class SolveProgress:
    """``progress(k, change)`` for :func:`hjverify.solver.solve`: sweeps done, the error bound against the target
    and, for γ < 1, the total the contraction predicts (so the line shows the remaining time); for a horizon the
    total is the horizon; otherwise sweeps and the last change."""

    def __init__(self, settings, show: bool | None = None, stream=None):
        self.gamma, self.tol, self.horizon = float(settings.gamma), float(settings.tol), settings.horizon
        self.steps = int(getattr(settings, "steps", 1))
        total = None if self.horizon is None else int(self.horizon) // self.steps
        self.bar = Bar("solve", total=total, unit="sweep", show=show, stream=stream)

    def __call__(self, k: int, change: float) -> None:
        if self.gamma < 1.0:
            q = self.gamma ** self.steps
            bound = q / (1.0 - q) * change
            left = sweeps_left(change, q, self.tol)
            self.bar.set(k, total=k + left, bound=f"{bound:.2e}", target=f"{self.tol:.0e}", left=left)
        else:
            self.bar.set(k, change=f"{change:.2e}")

    def close(self) -> None:
        self.bar.close()


__all__ = ["MODES", "PLAIN_EVERY", "Bar", "SolveProgress", "Stages", "enabled", "mode", "say", "set_mode", "sweeps_left"]
