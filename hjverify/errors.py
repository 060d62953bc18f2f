"""The errors hjverify raises: one hierarchy, one place.

Library code raises these with messages in API terms (argument and field names, the value received, the fix);
the command line maps them once, in :func:`hjverify.cli.main`, to a one-line message and exit status 2. An error
may name the argument it is about (``param``), so the command line can name the matching flag.

* :class:`HjverifyError` — base of everything below.
* :class:`InputError` — a bad argument or value (also a ``ValueError``).
* :class:`ArtifactError` — a file that is not a valid hjverify artifact: missing, wrong format or version,
  corrupted, edited, or inconsistent with what it claims.
* :class:`CheckpointError` — an invalid training checkpoint (an :class:`ArtifactError`).
* :class:`CriticError` — a critic that cannot be loaded or evaluated (also an :class:`InputError`).
* :class:`ResourceError` — the work cannot fit in the memory available (also a ``MemoryError``).
"""

from __future__ import annotations


class HjverifyError(Exception):
    """Base of hjverify's errors. ``param`` names the argument the error is about, when there is one."""

    def __init__(self, message: str, *, param: str | None = None):
        super().__init__(message)
        self.param = param


class InputError(HjverifyError, ValueError):
    """A bad argument or value."""


class ArtifactError(InputError):
    """A file that is not a valid hjverify artifact."""


class CheckpointError(ArtifactError):
    """A training checkpoint that cannot be used."""


class CriticError(InputError):
    """A critic that cannot be loaded or evaluated."""


class ResourceError(HjverifyError, MemoryError):
    """The requested work does not fit in the memory available."""


__all__ = ["ArtifactError", "CheckpointError", "CriticError", "HjverifyError", "InputError", "ResourceError"]
