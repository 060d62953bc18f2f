"""A value grid measured against certificates: ``hjverify validate SOLUTION``.

On states drawn uniformly in the solution's grid box intersected with the system's sample box, the share of ``{V > 0}`` and of
``{V ≤ 0}`` that is certified safe, certified unsafe and undecided, each with a Clopper–Pearson 95 % interval.
"""

from __future__ import annotations

import numpy as np

from .. import horizon as hz
from ..errors import InputError
from ..horizon import EPISODE
from ..safeio import check_memory
from ..stats import share
from ..systems import difference
from .core import SAFE, UNDECIDED, UNSAFE, CertifySettings, certify_bytes, certify_states


def validate(solution, samples: int = 1000, horizon=EPISODE, seed: int = 0,
             settings: CertifySettings | None = None, certificate=None, *, resources=None) -> dict:
    """Certify ``samples`` uniform states (or take those of ``certificate``) and compare with the sign of the
    solution's interpolated value. ``horizon`` EPISODE means the solution's own horizon where it has one, else
    the system's episode."""
    system, grid = solution.system, solution.grid
    if certificate is not None:
        if certificate.system.describe() != system.describe():
            raise InputError(f"the certificate does not match the solution: "
                             f"{difference(certificate.system, system)} (the certificate's first)", param="certificate")
        cert = certificate
        states = cert.states
        inside = grid.contains(states)
        if not inside.all():
            raise InputError(f"{int(np.sum(~inside))} certified states lie outside the solution's grid box",
                             param="certificate")
    else:
        if isinstance(samples, bool) or int(samples) != samples or int(samples) < 1:
            raise InputError(f"samples must be a positive integer, got {samples!r}", param="samples")
        check_memory(certify_bytes(system, int(samples), hz.resolve(horizon, system)),
                     f"validating on {int(samples):,} states", "ask for fewer", param="samples")
        low, high = system.sample_box()
        lo = np.maximum(np.asarray(grid.low), low)
        hi = np.minimum(np.asarray(grid.high), high)
        states = np.random.default_rng(seed).uniform(lo, hi, size=(int(samples), grid.ndim))
        if horizon is EPISODE and solution.horizon is not None:
            horizon = solution.horizon
        cert = certify_states(system, states, horizon, settings, resources=resources)
    v = solution.value_at(states)
    out = {"solution": solution.provenance(), "samples": len(states), "seed": None if certificate else seed,
           "horizon": hz.to_json(cert.horizon), "certificate_seconds": cert.seconds,
           "certificate": cert.counts(),
           "certificate_sha256": cert.sha256, "certificate_checked": cert.checked}
    for name, mask in (("positive", v > 0), ("nonpositive", ~(v > 0))):
        n = int(mask.sum())
        out[name] = {"n": n, **{key: share(int(np.sum(mask & (cert.verdict == val))), n)
                                for key, val in (("certified_safe", SAFE), ("certified_unsafe", UNSAFE),
                                                 ("undecided", UNDECIDED))}}
    return out


def validation_rows(res: dict, solution_path: str) -> list[tuple[str, object]]:
    """What ``hjverify validate`` prints: per sign of the value, the certified shares with their intervals."""
    rows = [("solution", solution_path), ("horizon", "inf" if res["horizon"] is None else res["horizon"]),
            ("samples", res["samples"])]
    for name in ("positive", "nonpositive"):
        part = res[name]
        rows.append((f"V {'> 0' if name == 'positive' else '<= 0'}", f"{part['n']} states"))
        for key in ("certified_safe", "certified_unsafe", "undecided"):
            c = part[key]
            rows.append((f"  {key.replace('_', ' ')}", f"{100 * c['share']:.1f} % [{100 * c['ci95'][0]:.1f}, "
                                                       f"{100 * c['ci95'][1]:.1f}]"))
    for kind, c in (res.get("certificate_checked") or {}).items():
        rows.append((f"checked: {kind.replace('_', ' ')}", f"{c['n']} ({c['checked']})"))
    rows.append(("certificate seconds (when it was made)", res["certificate_seconds"]))
    return rows
