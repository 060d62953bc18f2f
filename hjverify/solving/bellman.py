"""The discounted safety Bellman backup, defined once for the solver, the learner and the audit.

Fisac et al., ICRA 2019, eq. 7, in the form their ``safety_rl`` code implements::

    Q_γ(s, a) = (1 − γ)·g(s) + γ·min{ g(s), V(f(s, a)) }          V = max_a Q

For γ = 1 this is the undiscounted viability (min-over-time) backup ``min{g, V∘f}``.
Conventions used throughout hjverify: a state is *safe* iff its value is ``> 0``; ``g < 0`` is failure.
"""

from __future__ import annotations

from ._xp import minimum

#: Stored in every artifact so readers know which operator produced the numbers.
BELLMAN_FORM = "Q(s,a) = (1-gamma)*g(s) + gamma*min(g(s), V(f(s,a))); V = max_a Q; safe iff V > 0"


def safety_backup(g, next_value, gamma: float):
    """One safety backup ``(1 − γ)·g + γ·min{g, next_value}``.

    Works elementwise on numpy arrays, JAX arrays and torch tensors (broadcasting as usual).

    Args:
        g: margin of the current state(s).
        next_value: value of the successor(s) (``V(f(s, a))``, or ``max_a' Q(s', a')``).
        gamma: discount in (0, 1]; ``1`` gives the undiscounted ``min{g, next_value}``.
    """
    if gamma == 1.0:
        return minimum(g, next_value)
    return (1.0 - gamma) * g + gamma * minimum(g, next_value)
