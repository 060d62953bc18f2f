"""The statistics behind every interval hjverify reports (the audit, validate, the experiment).

* :func:`clopper_pearson` — the exact binomial interval of a rate measured in one run;
* :func:`scenario_epsilon` — the scenario bound of Lin & Bansal (2023) for zero failures in ``n`` rollouts;
* :func:`zero_failure_bound` — ``ln(1/β)/n``: with zero failures in ``n`` independent trials the failure rate is
  below it with confidence ``1 − β``;
* :func:`rate_interval` — the range of a rate over every possible truth of undecided cases;
* :func:`bootstrap_ci` — the percentile bootstrap of a mean over seeds.
"""

from __future__ import annotations

import math

import numpy as np


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided ``level`` interval of a binomial rate with ``k`` successes in ``n`` trials."""
    from scipy.stats import beta

    a = 1 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def scenario_epsilon(n: int, beta: float) -> float:
    """ε with ``n = ⌈(2/ε)(ln(1/β) + 1)⌉`` (Lin & Bansal 2023): valid when none of the n rollouts fails."""
    return 2.0 * (math.log(1.0 / beta) + 1.0) / n if n else float("inf")


def zero_failure_bound(n: int, beta: float) -> float:
    """``ln(1/β)/n``: zero failures in ``n`` trials bound the failure rate by this with confidence ``1 − β``."""
    return math.log(1.0 / beta) / n if n else float("inf")


def rate_interval(a: int, b: int, u_same: int, u_other: int) -> dict:
    """Bounds of ``(a + x)/(b + y)`` over the truths of the undecided cases: ``a`` errors among ``b`` decided cases;
    ``u_same`` undecided cases labelled as the error would be, ``u_other`` the others."""
    lower = a / (b + u_other) if b + u_other else float("nan")
    upper = (a + u_same) / (b + u_same) if b + u_same else float("nan")
    return {"lower": lower, "upper": upper}


def share(k: int, n: int) -> dict:
    """``k`` of ``n`` as a count, a share and its Clopper–Pearson 95 % interval."""
    lo, hi = clopper_pearson(k, n) if n else (float("nan"), float("nan"))
    return {"count": int(k), "share": k / n if n else float("nan"), "ci95": [lo, hi]}


def bootstrap_ci(samples, rng: np.random.Generator, n_boot: int = 2000, level: float = 0.95):
    """``(mean, lo, hi)``: percentile bootstrap interval of the mean over axis 0 (seeds), column-wise for 2-D."""
    x = np.asarray(samples, dtype=np.float64)
    k = x.shape[0]
    idx = rng.integers(0, k, size=(n_boot, k))
    means = x[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return x.mean(axis=0), lo, hi


__all__ = ["bootstrap_ci", "clopper_pearson", "rate_interval", "scenario_epsilon", "share", "zero_failure_bound"]
