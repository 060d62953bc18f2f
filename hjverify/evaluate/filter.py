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
