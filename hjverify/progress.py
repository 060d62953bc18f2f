"""Progress a person can read on long work: one updating line on a terminal (tqdm), nothing otherwise.

The library never prints; its long functions take a ``progress`` callback. The command line builds these
reporters, which draw on stderr only when stderr is a terminal (a pipe, a file or CI sees nothing).
"""

from __future__ import annotations

import math
import sys


def enabled(stream=None) -> bool:
    """Whether progress should be drawn: the stream (default stderr) is a terminal."""
    stream = stream or sys.stderr
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or unusual streams
        return False


class Bar:
    """A tqdm line that is silent (and costs nothing) when disabled; usable as a context manager."""

    def __init__(self, desc: str, total: float | None = None, unit: str = "it", show: bool | None = None,
                 stream=None):
        self.show = enabled(stream) if show is None else bool(show)
        self._bar = None
        if self.show:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=stream or sys.stderr, dynamic_ncols=True,
                             leave=True, mininterval=0.2)

    def set(self, done: float, total: float | None = None, **postfix) -> None:
        """Absolute position ``done`` (of ``total``, which may change as estimates improve)."""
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


__all__ = ["Bar", "SolveProgress", "enabled", "sweeps_left"]
