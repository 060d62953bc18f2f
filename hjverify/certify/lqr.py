"""Bang-bang LQR policies for CartPole: push right iff ``−K s > 0``, with ``K`` from the discrete Riccati
equation of the Euler-discretised upright linearisation (a witness finder and the shield's backup, never a
proof by itself: every trajectory it produces is replayed)."""

from __future__ import annotations

import numpy as np
from numba import njit

#: (state weights Q, input weight R) of the gains tried in turn
LQR_WEIGHTS = (
    ((1.0, 1.0, 1.0, 1.0), 1.0),
    ((1.0, 10.0, 10.0, 1.0), 1.0),
    ((0.01, 0.1, 10.0, 1.0), 0.01),
    ((0.1, 0.1, 10.0, 1.0), 0.01),
    ((1.0, 1.0, 10.0, 1.0), 0.1),
    ((0.1, 1.0, 100.0, 10.0), 1e-3),
)


def linearization(p) -> tuple[np.ndarray, np.ndarray]:
    """``(A_d, B_d)`` of the Euler step around the upright equilibrium, input = force in newtons."""
    den = p.length * (4.0 / 3.0 - p.masspole / p.total_mass)
    A = np.zeros((4, 4))
    B = np.zeros(4)
    A[0, 1] = A[2, 3] = 1.0
    A[3, 2] = p.gravity / den
    B[3] = -1.0 / p.total_mass / den
    A[1, 2] = -p.polemass_length * A[3, 2] / p.total_mass
    B[1] = 1.0 / p.total_mass - p.polemass_length * B[3] / p.total_mass
    return np.eye(4) + p.tau * A, p.tau * B


def lqr_gain(p, q, r: float) -> np.ndarray:
    """The discrete LQR gain ``K`` (``u = −K s``) for state weights ``q`` and input weight ``r``."""
    from scipy.linalg import solve_discrete_are

    A, B = linearization(p)
    P = solve_discrete_are(A, B[:, None], np.diag(q), np.array([[r]]))
    return (B @ P @ A) / (r + B @ P @ B)


class BangBang:
    """The batched policy ``a = [−K s > 0]`` (action 1 pushes right)."""

    def __init__(self, K: np.ndarray, name: str):
        self.K = np.asarray(K, dtype=np.float64)
        self.__name__ = name

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Per row ``[K·s < 0]``, summed in the fixed order of :func:`bang_one` (elementwise: a row's action does
        not depend on its batch, and the compiled paths compute the same)."""
        s, K = np.asarray(states, np.float64), self.K
        return (K[0] * s[..., 0] + K[1] * s[..., 1] + K[2] * s[..., 2] + K[3] * s[..., 3] < 0).astype(np.int64)

    def one(self, state: np.ndarray) -> int:
        """The action for one state ``[4]`` (:func:`bang_one`: the sum in a fixed order, as compiled plans use)."""
        return bang_one(self.K, np.asarray(state, np.float64))


@njit(cache=True, nogil=True)
def bang_one(K, s) -> int:
    """``[K·s < 0]`` for one state, summed left to right."""
    return 1 if K[0] * s[0] + K[1] * s[1] + K[2] * s[2] + K[3] * s[3] < 0 else 0


def lqr_policies(system) -> list[BangBang]:
    return [BangBang(lqr_gain(system.params, q, r), f"bang-bang LQR Q={q} R={r:g}") for q, r in LQR_WEIGHTS]
