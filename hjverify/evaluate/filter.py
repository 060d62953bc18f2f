"""The least-restrictive safety filter (seed paper §3.2; Borquez et al.).

Vocabulary used everywhere in hjverify: the filter *overrides* the nominal action; the *shield rate* is the share
of steps on which it did.
"""

from __future__ import annotations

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


def horizon_threshold(gamma: float, horizon: int, margin_max: float) -> float:
    """``L·(1 − γ^H)``: a threshold at which the least-restrictive filter on the *exact* ``Q_γ`` holds for ``H`` steps.

    Proposition (docs/method.md, "The filter's horizon"): let ``L ≥ g(s)`` for every state. If ``t`` and ``V_γ(s₀)``
    are both at least ``L·(1 − γ^H)``, then under :func:`least_restrictive` on ``Q_γ`` with threshold ``t`` — any
    nominal actions — none of the states ``s₁ … s_H`` fails. Proof: the executed action has
    ``Q_γ(s_k, a_k) ≥ m_k = min(t, V_γ(s_k))`` (kept: above ``t``; overridden: the maximum), and the backup gives
    ``L − m_{k+1} ≤ (L − m_k)/γ``; a failed state has ``V_γ = g < 0``, i.e. ``L − m > L``. The superlevel sets of a
    discounted value are not invariant: a filter that rides their boundary loses up to ``(1 − γ)(g − t)/γ`` of
    value a step, so ``t = 0`` (the seed's) promises nothing beyond the first step, and as ``γ → 1`` the threshold
    needed goes to 0. A learned or grid critic ``Q̂`` is not ``Q_γ``: its error adds to the loss at every step.
    """
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma {gamma} is outside (0, 1]")
    if horizon < 0 or margin_max < 0:
        raise ValueError("horizon and margin_max must be >= 0")
    return float(margin_max) * (1.0 - float(gamma) ** int(horizon))
