"""Certificate files: format ``hjverify.certificate`` version 2.

Arrays ``states`` [N, d] float64, ``verdict`` int8 (1 safe, −1 unsafe, 0 undecided), ``witness_actions`` int16
(finite H: [N, H], −1 where there is no witness; H = inf: [N, L], each safe state's prefix into the invariant
set, −1 after it), ``refuted_by`` int32 (−1 where not refuted), ``method`` int8; metadata: system with parameters,
horizon (null: forever), the methods, the settings, the strategy's information (its invariant set and proofs),
the rounding rule, library versions and the content hash. Version 1 (read too) kept no H = inf prefixes.

Loading checks the hash, that the arrays agree with each other and with the system, and then the verdicts
themselves (:func:`hjverify.certify.recheck.check_certificate`): every witness is replayed, every H = inf prefix
replayed into the certified invariant set, every "failed at the start" checked; the other "unsafe" verdicts are
re-proven only with ``recheck=True``. ``Certificate.checked`` says what was checked.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..certify.core import Certificate, CertifySettings
from ..certify.recheck import check_certificate
from ..errors import ArtifactError, InputError
from ..horizon import FOREVER, from_json, to_json
from .artifact import check_hash, library_versions, read_artifact, write_artifact
from .solution import load_system
from .viability import ROUNDING

FORMAT, VERSION = "hjverify.certificate", 2


def save_certificate(cert, path: str | os.PathLike) -> Path:
    """Write a :class:`~hjverify.certify.Certificate`: ``states``, ``verdict``, ``witness_actions`` (finite H),
    ``refuted_by``, ``method`` and the metadata (system, horizon, methods, settings, versions, hash)."""
    arrays = {"states": cert.states, "verdict": cert.verdict.astype(np.int8),
              "refuted_by": cert.refuted_by.astype(np.int32), "method": cert.method.astype(np.int8)}
    if cert.witness_actions is not None:
        arrays["witness_actions"] = cert.witness_actions.astype(np.int16)
    meta = {
        "format": FORMAT, "format_version": VERSION, "system": cert.system.describe(),
        "horizon": to_json(cert.horizon), "verdicts": {"1": "safe (witness)", "-1": "unsafe (every action sequence fails "
                                              "by refuted_by)", "0": "undecided"},
        "methods": list(cert.methods), "settings": cert.settings.describe(), "summary": cert.summary(),
        "info": cert.info, "rounding": ROUNDING,
        "libraries": library_versions(),
    }
    path, digest = write_artifact(path, meta, arrays)
    cert.source, cert.sha256 = str(path), digest
    return path


def load_certificate(path: str | os.PathLike, resources=None, *, recheck: bool = False) -> Certificate:
    """Read a file of :func:`save_certificate`, checking its hash, its consistency and its verdicts (module doc).
    ``resources``: where the system's invariant set comes from (H = inf; default: computed in memory)."""
    meta, arrays = read_artifact(path, FORMAT, (1, VERSION), "certificate", param="certificate")
    check_hash(path, meta, arrays, param="certificate")
    try:
        s = dict(meta["settings"])
        settings = CertifySettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in s.items()})
        cert = Certificate(
            load_system(meta["system"]), from_json(meta["horizon"]), arrays["states"], arrays["verdict"],
            arrays.get("witness_actions"), arrays["refuted_by"], arrays["method"], tuple(meta["methods"]),
            settings, float(meta["summary"]["seconds"]), dict(meta["info"]), str(path), meta["sha256"],
        )
    except (KeyError, TypeError, ValueError, AttributeError, InputError) as exc:
        why = " ".join(str(exc).split())[:320]
        raise ArtifactError(f"{path}: certificate metadata is missing or invalid ({why})",
                            param="certificate") from None
    _check_certificate(path, cert)
    if cert.horizon is FOREVER and cert.witness_actions is None and np.any(cert.verdict == 1):
        raise ArtifactError(f"{path}: it keeps no prefixes for its H = inf 'safe' verdicts (a version-1 file, or an edited one), so "
                            "they cannot be checked; certify again with hjverify certify", param="certificate")
    cert.checked = check_certificate(cert, resources, unsafe=recheck, source=str(path))
    return cert


def _check_certificate(path, cert) -> None:
    """The arrays agree with each other and with the system (the hash only says the file is as written)."""
    def bad(why):
        return ArtifactError(f"{path}: certificate {why}", param="certificate")

    n, d = len(cert.states), cert.system.state_dim
    h = cert.horizon
    if cert.states.ndim != 2 or cert.states.shape[1] != d or not np.all(np.isfinite(cert.states)):
        raise bad(f"states are not finite [N, {d}] for {cert.system.name}")
    for name in ("verdict", "refuted_by", "method"):
        a = getattr(cert, name)
        if a.shape != (n,) or a.dtype.kind not in "iu":
            raise bad(f"{name} is not an integer array of length {n}")
    if not np.all(np.isin(cert.verdict, (-1, 0, 1))):
        raise bad("verdicts must be 1, -1 or 0")
    m = cert.method
    if np.any((m < -1) | (m >= len(cert.methods))) or np.any((m == -1) != (cert.verdict == 0)):
        raise bad("names a method it does not list (or a decided state without one)")
    ref = cert.refuted_by
    too_late = np.zeros(n, bool) if h is FOREVER else ref > h
    if np.any((cert.verdict == -1) & ((ref < 0) | too_late)) or np.any((cert.verdict != -1) & (ref != -1)):
        raise bad("refuted_by disagrees with the verdicts and the horizon")
    w = cert.witness_actions
    if w is not None and (w.ndim != 2 or w.shape[0] != n or (h is not FOREVER and w.shape[1] != h)):
        raise bad("witness_actions do not have shape [N, horizon] (H = inf: [N, prefix length])")
    if w is None and h is not FOREVER and np.any(cert.verdict == 1):
        raise bad("has 'safe' verdicts without witnesses")


__all__ = ["FORMAT", "VERSION", "load_certificate", "save_certificate"]
