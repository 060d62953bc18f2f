"""Checking a certificate that comes from a file: a hash says the file is as written, not that it is true.

:func:`check_certificate` re-establishes what each verdict claims before the certificate is used:

* **safe, finite H** — the stored witness is a full sequence of H valid actions and survives H steps when
  replayed with the system's float64 arithmetic (cheap: one vectorised replay);
* **safe, H = inf** — the stored prefix survives and ends inside the invariant set this installation certifies
  for the system (the strategy's own, built with ``resources``: the file's claim about its invariant set is not
  used);
* **unsafe, failed at the start** (``refuted_by`` 0) — the state has failed (``g < 0``);
* **unsafe, refuted later** — trusted unless ``unsafe=True``, which re-proves each one by certifying the state
  again (with the certificate's settings and no time limit): as costly as the original refutation;
* **undecided** — claims nothing.

Any verdict that fails its check refuses the whole certificate (:class:`~hjverify.errors.ArtifactError`, naming the
first bad row): a file that disagrees with its own proofs is not partly trusted.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import ArtifactError
from ..horizon import FOREVER
from .core import SAFE, UNSAFE, certify_states
from .replay import failed, prefix_reaches, survived
from .strategy import strategy_for


def check_certificate(cert, resources=None, *, unsafe: bool = False, source: str | None = None) -> dict:
    """Check ``cert`` as the module docstring says; return what was checked, for the output (``{"safe": ...,
    "unsafe": ..., "failed_at_start": ...}``), or raise :class:`ArtifactError`."""
    where = source or cert.source or "certificate"

    def bad(n, what, first):
        row = cert.states[first].tolist()
        return ArtifactError(f"{where}: {n} {what} (first: row {first}, state {row}); the certificate is not "
                             "usable — certify again with hjverify certify", param="certificate")

    safe = np.flatnonzero(cert.verdict == SAFE)
    ok = _safe_ok(cert, safe, resources)
    if not ok.all():
        kind = "witnesses that do not survive replay" if cert.horizon is not FOREVER else \
            "prefixes that do not survive replay into the certified invariant set"
        raise bad(int(np.sum(~ok)), f"'safe' verdicts with {kind}", int(safe[~ok][0]))
    dead = np.flatnonzero((cert.verdict == UNSAFE) & (cert.refuted_by == 0))
    alive = dead[~failed(cert.system, cert.states[dead])]
    if len(alive):
        raise bad(len(alive), "'unsafe at the start' verdicts for states that have not failed", int(alive[0]))
    later = np.flatnonzero((cert.verdict == UNSAFE) & (cert.refuted_by > 0))
    out = {"safe": {"n": len(safe), "checked": "witness replayed" if cert.horizon is not FOREVER else
                    "prefix replayed into the certified invariant set"},
           "failed_at_start": {"n": len(dead), "checked": "the start has failed"},
           "unsafe": {"n": len(later), "checked": "trusted (not re-proven; --recheck re-proves them)"}}
    if unsafe and len(later):
        settings = replace(cert.settings, time_limit=None)
        again = certify_states(cert.system, cert.states[later], cert.horizon, settings, resources=resources)
        lost = later[again.verdict != UNSAFE]
        if len(lost):
            raise bad(len(lost), "'unsafe' verdicts that could not be re-proven", int(lost[0]))
        out["unsafe"]["checked"] = "re-proven"
    return out


def _safe_ok(cert, safe: np.ndarray, resources) -> np.ndarray:
    system, w = cert.system, cert.witness_actions
    if not len(safe):
        return np.ones(0, bool)
    if w is None:
        return np.zeros(len(safe), bool)
    rows = np.asarray(w[safe], np.int64)
    if cert.horizon is FOREVER:
        invariant = strategy_for(system, resources).invariant_set()
        return prefix_reaches(system, cert.states[safe], rows, invariant)
    ok = np.all((rows >= 0) & (rows < system.n_actions), axis=1)
    ok[ok] = survived(system, cert.states[safe[ok]], rows[ok]) == cert.horizon
    return ok


__all__ = ["check_certificate"]
