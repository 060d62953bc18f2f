"""Invariant-set proof records: format ``hjverify.invariant-proof`` version 1.

A proof record holds no arrays: the metadata names what was proved (``key``: the set's name, the system with its
parameters, the set's parameters and the proof's version) and the proof's statistics (``stats``), with library
versions and the content hash. :mod:`hjverify.cache` keeps them so a proof (CartPole's ellipsoid: about 10 s) runs
once per machine.
"""

from __future__ import annotations

import os
from pathlib import Path

from .._json import clean
from ..errors import ArtifactError
from .artifact import check_hash, library_versions, read_artifact, write_artifact

FORMAT, VERSION = "hjverify.invariant-proof", 1


def save_proof(key: dict, stats: dict, path: str | os.PathLike) -> tuple[Path, str]:
    """Write the statistics ``stats`` of the proof identified by ``key``; return ``(path, sha256)``."""
    meta = {"format": FORMAT, "format_version": VERSION, "key": key, "stats": stats, "libraries": library_versions()}
    return write_artifact(path, meta, {})


def load_proof(path: str | os.PathLike, key: dict) -> dict:
    """The statistics recorded at ``path`` for the proof ``key`` (with the file's path and hash); an
    :class:`ArtifactError` if the file is damaged or records another proof."""
    meta, arrays = read_artifact(path, FORMAT, (VERSION,), "invariant proof")
    check_hash(path, meta, arrays)
    if meta.get("key") != clean(key) or not isinstance(meta.get("stats"), dict):
        raise ArtifactError(f"{path}: records the proof of another set or system")
    return {**meta["stats"], "path": str(path), "sha256": meta["sha256"]}


__all__ = ["FORMAT", "VERSION", "load_proof", "save_proof"]
