"""A filter threshold with a reason, and the audit inside training.

:func:`certified_threshold` picks the smallest threshold ``t ≥ 0`` at which the critic's certified false-safe rate
— the share of certified-unsafe states it calls safe (``max_a Q̂ > t``), counting every undecided state it calls
safe as unsafe (the rate's upper bound) — is at most ``ε``, on a held-out certified sample. :func:`monitor_record`
is the audit's certified rates of the current critic on a fixed certified sample, cheap enough to log every few
episodes (the certificate is computed once and cached).
"""

from __future__ import annotations

import numpy as np

#: seeds of the certified samples training uses (the audit's default sample has seed 0, so all three differ)
MONITOR_SEED = 1
THRESHOLD_SEED = 2


def _fs_upper(q_max: np.ndarray, verdict: np.ndarray, t: np.ndarray) -> np.ndarray:
    """False-safe upper bound ``(a + u) / (n_unsafe + u)`` at each threshold in ``t`` (vectorised)."""
    from ..certify import UNDECIDED, UNSAFE

    uns = np.sort(q_max[verdict == UNSAFE])
    und = np.sort(q_max[verdict == UNDECIDED])
    a = len(uns) - np.searchsorted(uns, t, side="right")  # critic-safe (q > t) among certified unsafe
    u = len(und) - np.searchsorted(und, t, side="right")
    den = len(uns) + u
    return np.where(den > 0, (a + u) / np.maximum(den, 1), 0.0)


def certified_threshold(q_max: np.ndarray, cert, epsilon: float) -> dict:
    """The smallest ``t ≥ 0`` with certified false-safe rate (upper bound) ``≤ epsilon`` on ``cert``'s states,
    given the critic's ``q_max = max_a Q̂(s, a)`` there. The rate only falls as ``t`` grows, and only changes at
    the values ``q_max`` takes, so those (and 0) are the candidates."""
    q_max = np.asarray(q_max, np.float64)
    cand = np.unique(np.concatenate([[0.0], q_max[q_max >= 0.0]]))
    rates = _fs_upper(q_max, cert.verdict, cand)
    ok = np.flatnonzero(rates <= epsilon)
    t = float(cand[ok[0]]) if len(ok) else float(cand[-1])
    return {"rule": "certified", "threshold": t, "epsilon": float(epsilon),
            "false_safe_upper": float(_fs_upper(q_max, cert.verdict, np.array([t]))[0]),
            "met": bool(len(ok)), "sample": {"n": int(cert.n), "seed": THRESHOLD_SEED, "horizon": cert.horizon,
                                            "sha256": cert.sha256}}


def monitor_record(q_max: np.ndarray, cert, threshold: float) -> dict:
    """The critic's certified rates on the monitor sample at ``threshold`` (the audit's definitions)."""
    from ..audit import certified_rates

    r = certified_rates(np.asarray(q_max) > threshold, cert)
    return {"threshold": float(threshold), "false_safe": r["false_safe_rate"], "false_unsafe": r["false_unsafe_rate"],
            "critic_safe_share": r["critic_safe_share"]}


def training_certificates(system, cfg) -> dict:
    """The certified samples a configuration needs (computed once, cached like the audit's)."""
    from ..audit import certified_sample

    out = {}
    if cfg.monitor_every:
        out["monitor"] = certified_sample(system, cfg.monitor_samples, MONITOR_SEED)
    if cfg.threshold_rule == "certified":
        out["threshold"] = certified_sample(system, cfg.threshold_samples, THRESHOLD_SEED)
    return out
