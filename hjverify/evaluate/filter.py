"""The least-restrictive safety filter (seed paper §3.2; Borquez et al.).

Vocabulary used everywhere in hjverify: the filter *overrides* the nominal action; the *shield rate* is the share
of steps on which it did.
"""

from __future__ import annotations

import math

import numpy as np


def least_restrictive(q_safe: np.ndarray, nominal: np.ndarray, threshold: float = 0.0):
    """Execute the nominal action if ``Q_safe(s, a_nom) > threshold``, else ``argmax_a Q_safe(s, a)``.

    Args:
        q_safe: safety Q-values, shape ``[n_actions]`` or ``[batch, n_actions]``.
        nominal: the nominal (policy's) action index, scalar or ``[batch]``.
        threshold: the level above which an action is trusted.

    Returns:
        ``(executed, overridden)``: action indices and booleans (True where the filter overrode).
    """
    q = np.asarray(q_safe)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    nom = np.atleast_1d(np.asarray(nominal, dtype=np.int64))
    q_nom = q[np.arange(len(nom)), nom]
    overridden = ~(q_nom > threshold)
    executed = np.where(overridden, np.argmax(q, axis=1), nom)
    if single:
        return int(executed[0]), bool(overridden[0])
    return executed, overridden


def horizon_threshold(gamma: float, horizon: int, margin_max: float, error: float = 0.0) -> float:
    """``L·(1 − γ^H) + 2e·(1 − γ^H)/(1 − γ)``: a threshold at which the least-restrictive filter on a critic within
    ``e`` (``error``) of the exact ``Q_γ`` holds for ``H`` steps (``2eH`` for ``γ = 1``).

    Proposition (docs/method.md, "The filter's horizon"): let ``L ≥ g(s)`` for every state and
    ``|Q̂ − Q_γ| ≤ e``. If ``t`` and ``V_γ(s₀)`` are both at least this threshold, then under
    :func:`least_restrictive` on ``Q̂`` with threshold ``t`` — any nominal actions — none of the states
    ``s₁ … s_H`` fails. Proof: the executed action has ``Q_γ(s_k, a_k) ≥ m_k − 2e`` with
    ``m_k = min(t, V_γ(s_k))`` (kept: ``Q̂ > t``; overridden: ``Q̂``'s maximum), and the backup gives
    ``L − m_{k+1} ≤ (L − m_k + 2e)/γ``; a failed state has ``V_γ = g < 0``, i.e. ``L − m > L``. The superlevel sets
    of a discounted value are not invariant: a filter that rides their boundary loses up to ``(1 − γ)(g − t)/γ``
    of value a step, so ``t = 0`` (the seed's) promises nothing, not even one step (``H = 1`` needs ``L(1 − γ)``);
    as ``γ → 1`` the exact critic's threshold goes to 0, and a critic's error counts about ``2H`` times.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma {gamma} is outside (0, 1]")
    if isinstance(horizon, bool) or not (isinstance(horizon, (int, np.integer)) and horizon >= 0):
        raise ValueError(f"horizon {horizon!r} is not a whole number of steps >= 0")
    if not (math.isfinite(margin_max) and margin_max >= 0 and math.isfinite(error) and error >= 0):
        raise ValueError("margin_max and error must be finite and >= 0")
    decay = float(gamma) ** int(horizon)
    steps = int(horizon) if gamma == 1.0 else (1.0 - decay) / (1.0 - float(gamma))  # sum of gamma^j, j < H
    return float(margin_max) * (1.0 - decay) + 2.0 * float(error) * steps
