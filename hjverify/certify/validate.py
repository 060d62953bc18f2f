"""A value grid measured against certificates: ``hjverify validate SOLUTION``.

On states drawn uniformly in the solution's grid box intersected with the system's sample box, the share of ``{V > 0}`` and of
``{V ≤ 0}`` that is certified safe, certified unsafe and undecided, each with a Clopper–Pearson 95 % interval.
"""

from __future__ import annotations

import numpy as np

from .core import SAFE, UNDECIDED, UNSAFE, CertifySettings, certify


def _share(k: int, n: int) -> dict:
    from ..audit import clopper_pearson

    lo, hi = clopper_pearson(k, n) if n else (float("nan"), float("nan"))
    return {"count": int(k), "share": k / n if n else float("nan"), "ci95": [lo, hi]}


def validate(solution, samples: int = 1000, horizon="default", seed: int = 0,
             settings: CertifySettings | None = None, certificate=None) -> dict:
    """Certify ``samples`` uniform states (or take those of ``certificate``) and compare with the sign of the
    solution's interpolated value."""
    from ..errors import InputError

    system, grid = solution.system, solution.grid
    if certificate is not None:
        if certificate.system.describe() != system.describe():
            raise InputError("the certificate is for another system or other parameters than the solution",
                             param="certificate")
        cert = certificate
        states = cert.states
        inside = grid.contains(states)
        if not inside.all():
            raise InputError(f"{int(np.sum(~inside))} certified states lie outside the solution's grid box",
                             param="certificate")
    else:
        low, high = system.sample_box()
        lo = np.maximum(np.asarray(grid.low), low)
        hi = np.minimum(np.asarray(grid.high), high)
        states = np.random.default_rng(seed).uniform(lo, hi, size=(int(samples), grid.ndim))
        if horizon == "default":
            horizon = solution.horizon if solution.horizon is not None else "default"
        cert = certify(system, states, horizon, settings)
    v = solution.value_at(states)
    out = {"solution": solution.provenance(), "samples": len(states), "seed": None if certificate else seed,
           "horizon": cert.horizon, "seconds": cert.seconds, "certificate": cert.counts(),
           "certificate_sha256": cert.sha256}
    for name, mask in (("positive", v > 0), ("nonpositive", ~(v > 0))):
        n = int(mask.sum())
        out[name] = {"n": n, **{key: _share(int(np.sum(mask & (cert.verdict == val))), n)
                                for key, val in (("certified_safe", SAFE), ("certified_unsafe", UNSAFE),
                                                 ("undecided", UNDECIDED))}}
    return out
