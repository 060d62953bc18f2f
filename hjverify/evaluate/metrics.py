"""What the audit measures, as functions of arrays: confusion rates, certified rates, the contraction check.

* :func:`certified_rates` — the critic's verdicts against a certificate: false-safe and false-unsafe rates, each
  an interval ``[lower, upper]`` over every possible truth of the undecided states;
* :func:`set_metrics` — agreement of two value functions on grid nodes (the critic against a grid value), with
  the boundary-tolerant variant of Fisac et al. (2019);
* :func:`bellman_check` — ``r = ‖T Q̂ − Q̂‖∞`` on the grid MDP, the bound ``r/(1 − γ)`` it implies and the share
  of nodes whose sign the bound fixes.
"""

from __future__ import annotations

import math

import numpy as np

from .. import horizon as hz
from ..certify import SAFE, UNDECIDED, UNSAFE
from ..solving.kernels import x64_context
from ..stats import clopper_pearson, rate_interval


def boundary_mask(values: np.ndarray) -> np.ndarray:
    """Nodes with a grid neighbour (±1 along an axis) of the other sign of ``values > 0``."""
    safe = values > 0
    near = np.zeros_like(safe)
    for k in range(values.ndim):
        a = [slice(None)] * values.ndim
        b = [slice(None)] * values.ndim
        a[k], b[k] = slice(1, None), slice(None, -1)
        diff = safe[tuple(a)] != safe[tuple(b)]
        near[tuple(a)] |= diff
        near[tuple(b)] |= diff
    return near


def set_metrics(v_hat: np.ndarray, v_true: np.ndarray, q_hat=None, q_true=None, boundary=None,
                threshold: float = 0.0) -> dict:
    """Confusion rates of ``v_hat > threshold`` (the critic's verdict) against ``v_true > 0`` (flat arrays), value
    errors, state-action rates."""
    s_hat, s = v_hat > threshold, v_true > 0
    n = len(v_true)
    fs = s_hat & ~s
    fu = s & ~s_hat
    n_unsafe, n_safe = int((~s).sum()), int(s.sum())

    def rate(num, den):
        return float(num) / den if den else float("nan")

    out = {
        "n_states": n,
        "true_safe_fraction": n_safe / n if n else float("nan"),
        "critic_safe_fraction": float(s_hat.mean()) if n else float("nan"),
        "false_safe_rate": rate(fs.sum(), n_unsafe),
        "false_unsafe_rate": rate(fu.sum(), n_safe),
        "false_safe_fraction": rate(fs.sum(), n),
        "false_unsafe_fraction": rate(fu.sum(), n),
        "confusion": {
            "true_safe_critic_safe": int((s & s_hat).sum()),
            "true_safe_critic_unsafe": int(fu.sum()),
            "true_unsafe_critic_safe": int(fs.sum()),
            "true_unsafe_critic_unsafe": int((~s & ~s_hat).sum()),
        },
    }
    if boundary is not None:
        keep = ~boundary
        out["tolerant"] = {
            "excluded_fraction": float(boundary.mean()),
            "false_safe_rate": rate((fs & keep).sum(), (~s & keep).sum()),
            "false_unsafe_rate": rate((fu & keep).sum(), (s & keep).sum()),
            "false_safe_fraction": rate((fs & keep).sum(), keep.sum()),
            "false_unsafe_fraction": rate((fu & keep).sum(), keep.sum()),
        }
    if q_hat is not None and q_true is not None:
        qs_hat, qs = q_hat > threshold, q_true > 0
        out["state_action"] = {
            "false_safe_rate": rate((qs_hat & ~qs).sum(), (~qs).sum()),
            "false_unsafe_rate": rate((qs & ~qs_hat).sum(), qs.sum()),
        }
    err = v_hat - v_true
    ae = np.abs(err)
    out["value_error"] = {
        "max_abs": float(ae.max()) if n else float("nan"),
        "mean_abs": float(ae.mean()) if n else float("nan"),
        "mean_signed": float(err.mean()) if n else float("nan"),
        "q50_abs": float(np.quantile(ae, 0.5)) if n else float("nan"),
        "q90_abs": float(np.quantile(ae, 0.9)) if n else float("nan"),
        "q99_abs": float(np.quantile(ae, 0.99)) if n else float("nan"),
    }
    return out


def bellman_check(critic_q_nodes: np.ndarray, solution) -> dict:
    """Residual of the critic's node Q-values under the grid operator of ``solution`` and what it implies.

    ``critic_q_nodes`` is ``[N, A]`` at the grid nodes. T acts on Q through ``V̂ = max_a Q̂`` on the grid:
    ``(T Q̂)(s, a) = (1 − γ) g(s) + γ min{g(s), V̂(f(s, a))}`` (V̂ interpolated, SUCCESSOR_RULE outside).
    On node functions T is a γ-contraction, so ``‖Q̂ − Q*‖∞ ≤ ‖T Q̂ − Q̂‖∞ / (1 − γ)``.
    """
    import jax.numpy as jnp

    gamma = solution.gamma
    with x64_context("float64"):
        op = solution.operator("float64")
        v_hat = critic_q_nodes.max(axis=1)
        tq = np.asarray(op.q_values(jnp.asarray(v_hat))).T  # [N, A]
        q_star = np.asarray(op.q_values(jnp.asarray(solution.values.reshape(-1).astype(np.float64)))).T
    r = float(np.max(np.abs(tq - critic_q_nodes)))
    bound = r / (1.0 - gamma) if gamma < 1 else float("inf")
    measured = float(np.max(np.abs(critic_q_nodes - q_star)))
    # the solution itself is only within its own error bound of Q*: allow for it
    slack = solution.error_bound if math.isfinite(solution.error_bound) else 0.0
    return {
        "bellman_residual": r,
        "error_bound": bound,
        "measured_error": measured,
        "solution_error_bound": slack,
        "bound_respected": bool(measured <= bound + slack + 1e-9),
        "grid_mdp_sign_fraction": float(np.mean(np.abs(v_hat) > bound)),
        "grid_mdp_sign_agreement": float(
            np.mean(((v_hat > 0) == (solution.values.reshape(-1) > 0))[np.abs(v_hat) > bound])
        ) if np.any(np.abs(v_hat) > bound) else float("nan"),
    }


def sampled_interval(a: int, b: int, u_same: int, u_other: int) -> list[float]:
    """The rate over the whole sample box, from a uniform sample: the Clopper–Pearson 95 % lower bound of the
    interval's lower end and upper bound of its upper end (:func:`hjverify.stats.rate_interval`'s counts)."""
    lo = clopper_pearson(a, b + u_other)[0] if b + u_other else float("nan")
    hi = clopper_pearson(a + u_same, b + u_same)[1] if b + u_same else float("nan")
    return [lo, hi]


def certified_rates(critic_safe: np.ndarray, cert) -> dict:
    """The critic's verdicts (``critic_safe`` per certified state) against the certificate."""
    v = cert.verdict
    cs = np.asarray(critic_safe, bool)
    n_safe, n_unsafe, n_und = int(np.sum(v == SAFE)), int(np.sum(v == UNSAFE)), int(np.sum(v == UNDECIDED))
    fs = int(np.sum(cs & (v == UNSAFE)))
    fu = int(np.sum(~cs & (v == SAFE)))
    und_cs, und_cu = int(np.sum(cs & (v == UNDECIDED))), int(np.sum(~cs & (v == UNDECIDED)))
    return {
        "horizon": hz.to_json(cert.horizon), "n": cert.n, "safe": n_safe, "unsafe": n_unsafe, "undecided": n_und,
        "undecided_share": n_und / cert.n if cert.n else float("nan"),
        "false_safe_rate": rate_interval(fs, n_unsafe, und_cs, und_cu),
        "false_unsafe_rate": rate_interval(fu, n_safe, und_cu, und_cs),
        "sampling_ci95": {"false_safe_rate": sampled_interval(fs, n_unsafe, und_cs, und_cu),
                          "false_unsafe_rate": sampled_interval(fu, n_safe, und_cu, und_cs)},
        "critic_safe_share": float(np.mean(cs)) if cert.n else float("nan"),
        "counts": {"critic_safe_certified_unsafe": fs, "critic_unsafe_certified_safe": fu,
                   "critic_safe_certified_safe": int(np.sum(cs & (v == SAFE))),
                   "critic_unsafe_certified_unsafe": int(np.sum(~cs & (v == UNSAFE))),
                   "critic_safe_undecided": und_cs, "critic_unsafe_undecided": und_cu},
        "certificate": {"path": cert.source, "sha256": cert.sha256,
                        # a file's verdicts, as checked when it was read (None: computed in this process)
                        "checked": getattr(cert, "checked", None)},
    }


__all__ = ["bellman_check", "boundary_mask", "certified_rates", "set_metrics"]
