"""How long "safe" has to last: a number of steps, :data:`FOREVER`, or :data:`EPISODE`.

One type for every command and function that asks (certify, validate, the audit, the command line):

* an ``int`` ``H ≥ 1`` — stay safe for ``H`` steps;
* :data:`FOREVER` — stay safe for ever (a certificate then needs a certified invariant set);
* :data:`EPISODE` — the system's episode length (:attr:`hjverify.systems.System.episode_steps`), or
  :data:`FOREVER` for a system without an episode.

:func:`resolve` turns a horizon into what a computation uses (an ``int`` or :data:`FOREVER`); :func:`parse` reads
the command line's spelling (``500``, ``inf``, ``episode``); files store an ``int`` or ``null`` for forever
(:func:`to_json`, :func:`from_json`).
"""

from __future__ import annotations

import argparse

from .errors import InputError


class _Named:
    """A named constant: compared by identity, printed by name."""

    __slots__ = ("_name",)

    def __init__(self, name: str):
        self._name = name

    def __repr__(self) -> str:
        return self._name

    def __reduce__(self):  # the same object after pickling (worker processes)
        return self._name


FOREVER = _Named("FOREVER")  #: safe for ever
EPISODE = _Named("EPISODE")  #: the system's episode length (FOREVER without an episode)

#: what a function that asks for a horizon accepts
Horizon = int | _Named


def resolve(horizon, system=None):
    """``horizon`` as a computation uses it: a positive ``int`` or :data:`FOREVER` (:data:`EPISODE` becomes the
    system's episode length)."""
    if horizon is EPISODE:
        if system is None:
            raise InputError("horizon EPISODE needs a system to read the episode length from", param="horizon")
        return FOREVER if system.episode_steps is None else int(system.episode_steps)
    if horizon is FOREVER:
        return FOREVER
    if horizon is None or isinstance(horizon, str):
        raise InputError(f"horizon {horizon!r} is not a horizon; give a number of steps, hjverify.FOREVER or "
                         "hjverify.EPISODE (on the command line: a number, inf or episode)", param="horizon")
    if isinstance(horizon, bool) or not float(horizon).is_integer() or int(horizon) < 1:
        raise InputError(f"horizon must be a positive number of steps, FOREVER or EPISODE, got {horizon!r}",
                         param="horizon")
    return int(horizon)


def parse(text: str | None):
    """The command line's horizon: a number of steps, ``inf`` / ``forever``, or ``episode`` (also when absent)."""
    if text is None or text.strip().lower() == "episode":
        return EPISODE
    if text.strip().lower() in ("inf", "infinity", "forever"):
        return FOREVER
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"horizon {text!r} is not a number of steps, inf or episode", param="horizon") from None
    return resolve(value)


def argument(text: str):
    """:func:`parse` for an argparse option (its error is argparse's one line)."""
    try:
        return parse(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def steps(horizon, otherwise: int) -> int:
    """The number of steps a search runs for: ``horizon`` itself, or ``otherwise`` for :data:`FOREVER`."""
    return otherwise if horizon is FOREVER else int(horizon)


def to_json(horizon):
    """A resolved horizon as a file stores it: the number of steps, or ``None`` (null) for forever."""
    return None if horizon is FOREVER else int(horizon)


def from_json(value):
    """Inverse of :func:`to_json`."""
    return FOREVER if value is None else resolve(value)


def label(horizon) -> str:
    """``"forever"`` or ``"500 steps"``."""
    return "forever" if horizon is FOREVER else f"{int(horizon)} steps"


def short(horizon) -> str:
    """``"inf"`` or ``"500"`` (file names, table cells)."""
    return "inf" if horizon is FOREVER else str(int(horizon))


__all__ = ["EPISODE", "FOREVER", "Horizon", "argument", "from_json", "label", "parse", "resolve", "short", "steps",
           "to_json"]
