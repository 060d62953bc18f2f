"""A filter threshold with a reason, and the audit inside training.

:func:`certified_threshold` picks the smallest threshold ``t ≥ 0`` at which the critic's certified false-safe rate
— the share of certified-unsafe states it calls safe (``max_a Q̂ > t``), counting every undecided state it calls
safe as unsafe (the rate's upper bound) — is at most ``ε``, on a held-out certified sample. :func:`monitor_record`
is the audit's certified rates of the current critic on a fixed certified sample, cheap enough to log every few
episodes (the certificate is computed once and cached).
"""

from __future__ import annotations

import math

import numpy as np

from ..cache import DiskCache
from ..certify import UNDECIDED, UNSAFE
from ..evaluate.critics import agent_critic
from ..evaluate.metrics import certified_rates
from ..evaluate.rollouts import run_filtered, start_states

#: seeds of the certified samples training uses (the audit's default sample has seed 0, so all three differ)
MONITOR_SEED = 1
THRESHOLD_SEED = 2


def _fs_upper(q_max: np.ndarray, verdict: np.ndarray, t: np.ndarray) -> np.ndarray:
    """False-safe upper bound ``(a + u) / (n_unsafe + u)`` at each threshold in ``t`` (vectorised)."""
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
    r = certified_rates(np.asarray(q_max) > threshold, cert)
    return {"threshold": float(threshold), "false_safe": r["false_safe_rate"], "false_unsafe": r["false_unsafe_rate"],
            "critic_safe_share": r["critic_safe_share"]}


def training_certificates(system, cfg, cache: DiskCache | None = None) -> dict:
    """The certified samples a configuration needs (computed once, cached like the audit's)."""
    cache = cache if cache is not None else DiskCache()
    out = {}
    if cfg.monitor_every:
        out["monitor"] = cache.certified_sample(system, cfg.monitor_samples, MONITOR_SEED)
    if cfg.threshold_rule in ("certified", "certified+closed-loop"):
        out["threshold"] = cache.certified_sample(system, cfg.threshold_samples, THRESHOLD_SEED)
    return out


def choose_threshold(agent, system, cfg, certs: dict) -> dict:
    """The deployed threshold of a trained agent: the fixed one, or the certified rule's on the held-out sample
    (then raised by the closed-loop check for ``certified+closed-loop``). Both trainers call this."""
    if "threshold" not in certs:
        return {"rule": "fixed", "threshold": float(cfg.threshold)}
    q_thr = agent_q_max(agent, certs["threshold"].states)
    choice = certified_threshold(q_thr, certs["threshold"], cfg.threshold_epsilon)
    if cfg.threshold_rule == "certified+closed-loop":
        loop = closed_loop_threshold(agent, system, choice["threshold"], q_thr, cfg.threshold_episodes, cfg.seed)
        choice = {**loop, "verified": loop["failures"] == 0, "certified": choice}
    return choice


def agent_q_max(agent, states: np.ndarray) -> np.ndarray:
    """``max_a Q̂_safe(s, a)`` of a torch agent at ``states``."""
    import torch

    with torch.no_grad():
        x = torch.as_tensor(np.asarray(states), dtype=torch.float32)
        return agent.safety(x).max(dim=1).values.numpy()


ROLLOUT_SEED = 50_000  #: reset seeds of the closed-loop check (the experiment's evaluation uses 10,000 + seed)


def closed_loop_threshold(agent, system, start: float, q_max: np.ndarray, episodes: int, seed: int) -> dict:
    """Raise the threshold from ``start`` (the certified rule's) until the filter, with a uniformly random
    nominal policy, survives ``episodes`` held-out episodes from the environment's reset distribution without a
    failure; candidates ``start·{1, 1.25, 1.5, 2, 3, 4, 6, 8}`` and finally above every value of ``q_max`` (the
    filter then always plays the critic's safest action). Returns the choice and every candidate's count. Zero
    failures in N episodes bounds the failure rate by ``ln(1/β)/N`` with confidence ``1 − β``."""
    critic = agent_critic(agent, system)
    base = max(float(start), 1e-4)
    top = float(np.max(q_max)) * (1 + 1e-6) + 1e-9
    cands = sorted({min(base * f, top) for f in (1, 1.25, 1.5, 2, 3, 4, 6, 8)} | {top})
    s0 = ROLLOUT_SEED + 1000 * int(seed)
    starts = start_states("reset", system, critic, None, episodes, np.random.default_rng(s0), s0)
    tried = []
    for t in cands:
        failed = run_filtered(system, critic, t, starts, "uniform random", critic, s0, system.episode_steps)[0]
        tried.append({"threshold": t, "failures": int(np.sum(failed))})
        if not np.any(failed):
            break
    best = min(tried, key=lambda r: (r["failures"], r["threshold"]))
    return {"rule": "certified+closed-loop", "threshold": best["threshold"], "start": float(start),
            "episodes": int(episodes), "failures": best["failures"], "tried": tried,
            "failure_bound_beta_1e-3": math.log(1e3) / episodes if best["failures"] == 0 else None,
            "reset_seeds": [s0, s0 + episodes - 1]}
