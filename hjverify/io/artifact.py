"""The artifact mechanism every hjverify file uses: ``.npz`` with plain arrays and a JSON ``metadata`` string.

:func:`write_artifact` writes atomically (:func:`hjverify.safeio.atomic_path`: a temporary name in the target
folder, flushed and renamed, so an interrupted write never leaves a partial file under the final name) with a
``sha256`` in the metadata that covers the metadata (canonical JSON, without the hash itself) and the hashed
arrays; :func:`read_artifact` checks the file before anything in it is parsed (a regular file of bounded size, an
archive within its size limits, only ``.npy`` members) and unpickles nothing; :func:`check_hash` verifies the hash.
The formats built on it: solutions (:mod:`.solution`), certificates (:mod:`.certificate`), viability kernels
(:mod:`.viability`), invariant-set proofs (:mod:`.invariant`).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import zipfile
from pathlib import Path

import numpy as np

from .._json import clean, dumps, loads_untrusted
from ..errors import ArtifactError
from ..safeio import atomic_path, check_npz, check_output, regular_file


def library_versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for name in ("hjverify", "numpy", "jax", "jaxlib", "scipy", "torch", "gymnasium"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def array_hash(a: np.ndarray) -> str:
    """sha256 over dtype, shape and the C-order bytes of ``a``."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def file_hash(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def content_hash(metadata: dict, arrays: dict[str, np.ndarray]) -> str:
    """sha256 of the canonical JSON of ``metadata`` (its own ``sha256`` key left out) and of ``arrays``."""
    h = hashlib.sha256()
    meta = {k: v for k, v in metadata.items() if k != "sha256"}
    h.update(json.dumps(clean(meta), sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(array_hash(arrays[name]).encode())
    return h.hexdigest()


def write_artifact(path: str | os.PathLike, metadata: dict, arrays: dict[str, np.ndarray],
                   derived: dict[str, np.ndarray] | None = None) -> tuple[Path, str]:
    """Write an ``.npz`` artifact atomically: ``arrays`` and ``derived`` arrays (for readers, not hashed) and a
    JSON ``metadata`` string whose ``sha256`` covers the metadata and ``arrays``. Returns ``(path, sha256)``."""
    path = check_output(path)
    meta = clean(metadata)
    meta["sha256"] = content_hash(meta, arrays)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, metadata=np.array(dumps(meta)), **arrays, **(derived or {}))
    return path, meta["sha256"]


def read_artifact(path: str | os.PathLike, fmt: str, versions, what: str, param: str | None = None,
                  members=None):
    """``(metadata, arrays)`` of an ``.npz`` artifact of format ``fmt`` in one of ``versions``. The file is checked
    first (a regular file, an archive within its size limits, only ``.npy`` members); nothing is unpickled. The
    content hash is checked by the caller (it depends on the version)."""
    path = regular_file(path, f"{what} file", param)
    names = check_npz(path, what, param)
    if "metadata.npy" not in names:
        raise ArtifactError(f"{path}: not an hjverify {what} file (its members are {names[:6]})", param=param)
    if members is not None:  # only the arrays this kind of file has (nothing else is read)
        extra = [n for n in names if n != "metadata.npy" and not members(n[: -len(".npy")])]
        if extra:
            raise ArtifactError(f"{path}: unexpected members {extra[:4]} in a {what} file", param=param)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = z["metadata"]
            if raw.dtype.kind not in "US" or raw.shape != ():
                raise ValueError(f"metadata is a {raw.dtype} array of shape {raw.shape}, not one string")
            meta = loads_untrusted(str(raw))
            arrays = {k: z[k] for k in z.files if k != "metadata"}
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, RuntimeError,
            NotImplementedError) as exc:
        raise ArtifactError(f"{path}: not a readable hjverify {what} file ({str(exc)[:160]})", param=param) from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"{path}: metadata is a JSON {type(meta).__name__}, not an object", param=param)
    if meta.get("format") != fmt:
        raise ArtifactError(f"{path}: format is {meta.get('format')!r}, expected {fmt!r}", param=param)
    if meta.get("format_version") not in versions:
        raise ArtifactError(f"{path}: format version {meta.get('format_version')!r} is not supported (this "
                            f"hjverify reads {', '.join(map(str, versions))})", param=param)
    for name, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ArtifactError(f"{path}: array {name!r} has dtype {a.dtype}, not a number type", param=param)
    return meta, arrays


def check_hash(path, meta: dict, arrays: dict[str, np.ndarray], param: str | None = None) -> str:
    """Verify the ``sha256`` written by :func:`write_artifact`; return it."""
    if content_hash(meta, arrays) != meta.get("sha256"):
        raise ArtifactError(f"{path}: content does not match its recorded sha256 (file corrupted or edited)",
                            param=param)
    return meta["sha256"]


__all__ = ["array_hash", "check_hash", "content_hash", "file_hash", "library_versions", "read_artifact",
           "write_artifact"]
