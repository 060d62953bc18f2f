"""Audit a learned safety critic: what is certain first, grid comparisons after.

A critic ``Q̂`` (``[N, d] -> [N, |A|]``) calls a state safe iff ``max_a Q̂(s, a) > threshold``. The audit reports:

* **certified rates** — on a certified state sample inside the constraint set (:mod:`hjverify.certify`), the
  false-safe rate (critic-safe among the truly unsafe) and the false-unsafe rate, each as an interval
  ``[lower, upper]`` over every possible truth of the undecided states, and the undecided share
  (:mod:`.metrics`);
* **the closed loop** — the least-restrictive filter with the critic, in the system's Gymnasium environment, from
  the environment's reset distribution, from certified-safe states and from the critic's own safe set, under the
  checkpoint's policy and a uniformly random one; in the same run, with the same starts and nominal seeds, the
  exact grid ``Q_γ`` behind the same filter and the certified shield (:mod:`.rollouts`);
* **agreement with the grid values** — with ``V_γ`` (the critic's target) and the undiscounted (horizon) value on
  the grid nodes inside the constraint set, each beside the grid's own accuracy measured against the certificate;
* **the contraction check** on the grid MDP: ``r = ‖T Q̂ − Q̂‖∞``, the bound ``r/(1 − γ)`` and the share of nodes
  whose sign (for the grid MDP) it fixes.

:func:`run_audit` is the whole audit of one critic with :class:`AuditSettings` (what ``hjverify audit`` runs);
:func:`audit` is the measurement given the truths and the certificate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import horizon as hz
from ..cache import DiskCache
from ..certify import certify_states, strategy_for, validate
from ..errors import InputError
from ..horizon import EPISODE, FOREVER
from ..io.solution import load_solution
from ..options import setting
from ..progress import Stages
from ..solving import SolverSettings
from ..solving.grid import Grid
from ..systems import difference
from .critics import other_physics
from .filter import horizon_threshold
from .metrics import bellman_check, boundary_mask, certified_rates, set_metrics
from .rollouts import closed_loop


@dataclass(frozen=True)
class AuditSettings:
    """How much an audit measures. The fields' metadata carries the help text the command line shows."""

    samples: int = setting(20000, "certified states inside the constraint set for the certified rates (20,000: "
                           "a rate's 95 %% sampling interval is within ±1.4 points where its class holds a quarter of "
                           "the sample; the report states each interval)")
    rollouts: int = setting(100, "closed-loop episodes per row (100: a row's 95 %% interval is at most ±10 points, "
                            "[0, 3.6 %%] with no failure; 0: no closed loop)")
    seed: int = setting(0, "seed of the certified sample and of the closed loop")
    slice_points: int = setting(41, "points per axis of the picture of the critic against certified verdicts "
                                "(0: no picture)")
    nominal: str | None = setting(None, "also drive the closed loop with one of the system's own nominal policies "
                                  "(the kart: 'mpc racing', a racing MPC), with no filter too", metavar="NAME")
    nominal_rollouts: int = setting(20, "episodes per row for --nominal (an MPC solves a program every step)")
    recheck: bool = setting(False, "re-prove the 'unsafe' verdicts of a certified sample read from the cache (its "
                            "'safe' witnesses are always replayed; the report says which verdicts were checked)")
    allow_unconverged: bool = setting(False, "use truths that did not converge (the JSON and the report say so)")
    horizon: object = setting(EPISODE, "the certified verdicts' horizon: steps, inf or episode (episode: the "
                              "system's episode; for a system without one, forever where it has a certified invariant "
                              "set, else its undiscounted horizon or 100 steps)", parse=hz.argument, metavar="H")

    def __post_init__(self):
        if int(self.nominal_rollouts) < 1:
            raise InputError(f"nominal_rollouts must be >= 1, got {self.nominal_rollouts}", param="nominal_rollouts")
        if int(self.samples) < 1 or int(self.rollouts) < 0 or int(self.slice_points) < 0:
            raise InputError(f"samples must be >= 1 and rollouts, slice_points >= 0; got {self.samples}, "
                             f"{self.rollouts}, {self.slice_points}", param="samples")


# ---------------------------------------------------------------------------------------------------------
# The truths: checked before use


def check_truth(sol, system, gamma: float, horizon, what: str, allow_unconverged: bool = False, *,
                check_horizon: bool = True) -> list[str]:
    """Refuse a solution that is not the truth it is used as: another system or parameters, another γ or (with
    ``check_horizon``) another solver horizon, a grid outside the system's domain, non-finite or non-float
    values, or (unless ``allow_unconverged``) an iteration stopped before its stop rule. Returns warnings (an
    empty safe set is a computed answer, not an error, but it is reported)."""
    if sol.system.describe() != system.describe():
        raise InputError(f"{what} {sol.source or ''} does not match the critic: {difference(sol.system, system)} "
                         "(the solution's first)", param="solution")
    if abs(sol.gamma - gamma) > 1e-12:
        raise InputError(f"{what} {sol.source or ''} has gamma {sol.gamma}, expected {gamma}", param="solution")
    if check_horizon and sol.horizon != horizon:
        raise InputError(f"{what} {sol.source or ''} has horizon {sol.horizon}, expected {horizon}",
                         param="solution")
    low, high, _ = system.default_domain()
    if np.any(np.array(sol.grid.low) < np.array(low) - 1e-12) or np.any(np.array(sol.grid.high) > np.array(high) + 1e-12):
        raise InputError(f"{what} {sol.source or ''}: its grid box reaches outside the system's domain",
                         param="solution")
    if not np.issubdtype(sol.values.dtype, np.floating) or not np.all(np.isfinite(sol.values)):
        raise InputError(f"{what} {sol.source or ''}: values are not all finite floats", param="solution")
    if sol.status == "empty":
        return [f"{what}: {sol.message}"]
    if not sol.success and not allow_unconverged:
        raise InputError(f"{what} {sol.source or ''} did not converge ({sol.status}: {sol.message}); solve it "
                         "again, or allow unconverged truths", param="solution")
    return [f"{what}: used although it did not converge ({sol.status})"] if not sol.success else []


def load_truths(system, gamma: float, grid=None, discounted_path=None, undiscounted_path=None, *, cache=None,
                allow_unconverged: bool = False):
    """``(discounted, undiscounted)``: the grid truths an audit of a critic with discount ``gamma`` compares with.

    Each is read from its path when one is given, otherwise taken from ``cache`` (a :class:`~hjverify.cache.DiskCache`,
    the default) or solved on ``grid`` (or the given discounted solution's grid); both are checked with
    :func:`check_truth`. The undiscounted truth is the value over ``system.undiscounted_horizon`` steps where the
    system sets one.
    """
    cache = cache if cache is not None else DiskCache()
    if discounted_path:
        discounted = load_solution(discounted_path)
        grid = discounted.grid
    else:
        discounted = cache.solution(system, grid or Grid.for_system(system), SolverSettings(gamma=gamma))
    check_truth(discounted, system, gamma, None, "discounted solution", allow_unconverged)
    horizon = system.undiscounted_horizon
    if undiscounted_path:
        undiscounted = load_solution(undiscounted_path)
    else:
        undiscounted = cache.solution(system, discounted.grid, SolverSettings(gamma=1.0, horizon=horizon))
    if undiscounted.grid != discounted.grid:
        raise InputError("the undiscounted solution must be on the discounted one's grid", param="solution_inf")
    check_truth(undiscounted, system, 1.0, horizon, "undiscounted solution", allow_unconverged)
    return discounted, undiscounted


# ---------------------------------------------------------------------------------------------------------
# The report object and the audit


@dataclass
class AuditReport:
    """Everything an audit measured, with the provenance of the critic, the truths and the certificate.

    :func:`hjverify.evaluate.report.write_audit_report` renders it alone; the fields after ``info`` are in-memory
    data for the figures and are not part of the JSON.
    """

    system: str
    gamma: float
    threshold: float
    certified: dict
    closed_loop: dict | None
    grid: dict
    contraction: dict
    critic: dict = field(default_factory=dict)
    truths: dict = field(default_factory=dict)
    allow_unconverged: bool = False
    info: dict = field(default_factory=dict)
    critic_values: np.ndarray | None = field(default=None, repr=False)  #: max_a Q̂ on the grid nodes
    solutions: dict = field(default_factory=dict, repr=False)  #: the grid truths, for the figures
    certificate: object = field(default=None, repr=False)
    verdict_slice: dict | None = field(default=None, repr=False)  #: certified verdicts on a slice, for a figure

    def to_json(self) -> dict:
        return {
            "system": self.system, "gamma": self.gamma, "threshold": self.threshold,
            "certified": self.certified, "closed_loop": self.closed_loop, "grid": self.grid,
            "bellman_residual": self.contraction["bellman_residual"],
            "error_bound": self.contraction["error_bound"], "contraction": self.contraction,
            "critic": self.critic, "truths": self.truths, "allow_unconverged": self.allow_unconverged,
            "info": self.info,
        }

    def rows(self) -> list[tuple[str, object]]:
        """The labelled summary ``hjverify audit`` prints."""
        c = self.certified

        def interval(d):  # n/a: no state of the kind the rate divides by (e.g. no certified-safe state)
            if not (np.isfinite(d["lower"]) and np.isfinite(d["upper"])):
                return "n/a"
            return f"[{100 * d['lower']:.2f} %, {100 * d['upper']:.2f} %]"

        rows = [("system", self.system), ("gamma", self.gamma), ("threshold", self.threshold),
                ("certified states", f"{c['n']} ({c['safe']} safe, {c['unsafe']} unsafe, {c['undecided']} "
                                     "undecided)"),
                ("false-safe rate (certified)", interval(c["false_safe_rate"])),
                ("false-unsafe rate (certified)", interval(c["false_unsafe_rate"]))]
        for name, key in (("false-safe", "false_safe_rate"), ("false-unsafe", "false_unsafe_rate")):
            lo, hi = c.get("sampling_ci95", {}).get(key, (float("nan"), float("nan")))
            rows.append((f"{name} rate over the sample box (95 %)",
                         f"[{100 * lo:.2f} %, {100 * hi:.2f} %]" if np.isfinite(lo) and np.isfinite(hi) else "n/a"))
        for row in (self.closed_loop or {}).get("rows", []):
            rows.append((f"closed loop: {row['filter']}, {row['starts']}, {row['nominal']}",
                         f"{row['failures']}/{row['episodes']} failed"
                         f"{' of the certified starts' if 'uncertified_starts_failed' in row else ''}, "
                         f"{row.get('certified_starts', '?')} starts certified, "
                         + (f"shield rate {100 * row['shield_rate']:.1f} %" if row["episodes"] else "shield rate n/a")
                         + _failure_steps_text(row.get("failure_steps"))))
        fh = self.info.get("filter_horizon")
        if fh:
            rows.append(("filter's horizon threshold L(1-gamma^H)",
                         f"{fh['value']:.4g} (L = {fh['margin_max_on_nodes']:.4g}, H = {fh['horizon']}): the "
                         f"threshold is {'at or above' if fh['threshold_at_or_above'] else 'below'} it"))
        return rows + [("Bellman residual", self.contraction["bellman_residual"]),
                       ("error bound r/(1-gamma)", self.contraction["error_bound"])]


def _failure_steps_text(fs: dict | None) -> str:
    if not fs or not fs["examined"]:
        return ""
    return (f"; of {fs['examined']} failures, the certified-safe set left on a trusted step {fs['trusted']}, on a "
            f"fallback step {fs['fallback']}, unattributed {fs['unattributed']}")


def filter_horizon(margin: np.ndarray, gamma: float, horizon, threshold: float) -> dict | None:
    """The threshold at which the least-restrictive filter on the exact ``Q_γ`` is proven to hold for ``horizon``
    steps (:func:`.filter.horizon_threshold`, error 0), with ``L`` the largest of ``margin`` (a solution's, on its
    nodes): the largest margin where a node sits at the maximum (the built-in systems' default grids, whose odd
    node counts put a node at the centre), else an underestimate, and the threshold with it. None for an unbounded
    horizon."""
    if not isinstance(horizon, int) or isinstance(horizon, bool):
        return None
    top = max(float(np.max(margin)), 0.0)
    value = horizon_threshold(gamma, horizon, top)
    return {"value": value, "margin_max_on_nodes": top, "horizon": horizon, "threshold": float(threshold),
            "threshold_at_or_above": bool(threshold >= value)}


def grid_agreement(v_hat_nodes, q_hat_nodes, sol, cert, threshold: float) -> dict:
    """Agreement of the critic with one grid value on the nodes inside the constraint set, and that grid's own
    accuracy against the certificate."""
    inside = sol.margin.reshape(-1) >= 0
    q_true = sol.q_values().reshape(sol.system.n_actions, -1).T
    m = set_metrics(v_hat_nodes[inside], sol.values.reshape(-1)[inside].astype(np.float64), q_hat_nodes[inside],
                    q_true[inside], boundary_mask(sol.values).reshape(-1)[inside], threshold)
    val = validate(sol, certificate=cert)
    m["grid_accuracy"] = {"positive": val["positive"], "nonpositive": val["nonpositive"]}
    return m


def verdict_slice(system, critic, n: int = 41, horizon=EPISODE, cache=None) -> dict:
    """Certified verdicts and the critic's ``max_a Q̂`` on an ``n × n`` grid of the system's verdict slice (inside
    its sample box), for the audit's picture."""
    (i, j), fixed = system.verdict_slice
    low, high = system.sample_box()
    u, v = np.meshgrid(np.linspace(low[i], high[i], n), np.linspace(low[j], high[j], n), indexing="ij")
    states = np.zeros((n * n, system.state_dim))
    states[:, i], states[:, j] = u.reshape(-1), v.reshape(-1)
    for k, val in fixed.items():
        states[:, k] = val
    cached = getattr(cache, "certificate_of", None)  # a DiskCache keeps the slice's verdicts for the next audit
    cert = (cached(system, states, horizon, f"slice{n}") if cached is not None
            else certify_states(system, states, horizon, resources=cache))
    return {"axes": [i, j], "fixed": {str(k): v for k, v in fixed.items()}, "n": n, "horizon": hz.to_json(cert.horizon),
            "states": states, "verdict": cert.verdict, "critic": critic(states).max(axis=1)}


def audit(critic, discounted, undiscounted, certificate, *, rollouts: int = 100, seed: int = 0,
          allow_unconverged: bool = False, slice_points: int = 41, cache=None, stages: Stages | None = None,
          nominal: str | None = None, nominal_rollouts: int = 20) -> AuditReport:
    """Measure ``critic`` against ``certificate`` (certified states inside the constraint set), in the closed
    loop, and against the grid truths ``discounted`` (V_γ at its own γ) and ``undiscounted`` (γ = 1). ``stages``
    times each stage (announcing it as it starts); the report's ``info["timing"]`` has the times."""
    stages = stages if stages is not None else Stages(False)
    cache = cache if cache is not None else DiskCache()
    system = discounted.system
    if discounted.grid != undiscounted.grid:
        raise InputError("the discounted and undiscounted solutions must be on the same grid", param="solution")
    if abs(discounted.gamma - critic.gamma) > 1e-12:
        raise InputError(f"solution has gamma {discounted.gamma}, the critic {critic.gamma}", param="solution")
    if certificate.system.describe() != system.describe():
        raise InputError(f"the certificate does not match the solution: {difference(certificate.system, system)} "
                         "(the certificate's first)", param="certificate")
    warnings = (check_truth(discounted, system, critic.gamma, None, "discounted truth", allow_unconverged)
                + check_truth(undiscounted, system, 1.0, None, "undiscounted truth", allow_unconverged,
                              check_horizon=False))
    thr = float(critic.threshold)
    grid = discounted.grid
    nodes = grid.states(np.float64).reshape(-1, grid.ndim)
    with stages(f"critic on the certified sample and the {len(nodes):,} grid nodes"):
        certified = certified_rates(critic(certificate.states).max(axis=1) > thr, certificate)
        q_hat = critic(nodes)
    v_hat = q_hat.max(axis=1)
    truths = {"discounted": discounted, "undiscounted": undiscounted}
    with stages("agreement with the grid truths"):
        agreement = {k: grid_agreement(v_hat, q_hat, sol, certificate, thr) for k, sol in truths.items()}
    loop = None
    if rollouts and system.env_id is not None:
        with stages(f"closed loop ({rollouts} episodes per row)"):
            loop = closed_loop(critic, discounted, certificate, rollouts, seed=seed, cache=cache,
                               nominals_extra=[nominal] if nominal else [], extra_episodes=nominal_rollouts)
    with stages("Bellman residual"):
        contraction = bellman_check(q_hat, discounted)
    picture = None
    if slice_points:
        with stages(f"picture ({slice_points}x{slice_points} certified slice)"):
            picture = verdict_slice(system, critic, slice_points, certificate.horizon, cache)
    margin = discounted.margin  # computed once: the count inside the constraints and the filter's horizon
    return AuditReport(
        system.name, critic.gamma, thr, certified, loop, agreement, contraction,
        critic=critic.provenance(), truths={k: s.provenance() for k, s in truths.items()},
        allow_unconverged=allow_unconverged,
        info={"nodes": len(nodes), "nodes_inside_constraints": int(np.sum(margin >= 0)),
              "truth_warnings": warnings, "timing": stages.timing(),
              "filter_horizon": filter_horizon(margin, critic.gamma, certificate.horizon, thr)},
        critic_values=v_hat.reshape(grid.shape), solutions=truths, certificate=certificate,
        verdict_slice=picture,
    )


def run_audit(critic, settings: AuditSettings | None = None, *, grid: Grid | None = None, discounted_path=None,
              undiscounted_path=None, cache: DiskCache | None = None, stages: Stages | None = None) -> AuditReport:
    """The whole audit of ``critic``: its truths (:func:`load_truths`), the certified sample of
    ``settings.samples`` states (cached), then :func:`audit`; ``stages`` as there."""
    stages = stages if stages is not None else Stages(False)
    settings = settings or AuditSettings()
    cache = cache if cache is not None else DiskCache()
    physics = None if critic.params_given else other_physics(critic)
    if physics:
        raise InputError(physics, param="params")
    system = critic.system
    horizon, why = audit_horizon(system, settings.horizon, cache)
    with stages("grid truths (V_gamma and V_inf)"):
        discounted, undiscounted = load_truths(system, critic.gamma, grid, discounted_path, undiscounted_path,
                                               cache=cache, allow_unconverged=settings.allow_unconverged)
    with stages(f"certified sample ({settings.samples:,} states)"):
        cert = cache.certified_sample(system, settings.samples, settings.seed, horizon, recheck=settings.recheck)
    rep = audit(critic, discounted, undiscounted, cert, rollouts=settings.rollouts, seed=settings.seed,
                allow_unconverged=settings.allow_unconverged, slice_points=settings.slice_points, cache=cache,
                stages=stages, nominal=settings.nominal, nominal_rollouts=settings.nominal_rollouts)
    if why:
        rep.info["horizon_note"] = why
    return rep


def audit_horizon(system, horizon, cache=None) -> tuple:
    """``(horizon, note)``: the horizon the certified verdicts are about. EPISODE is the system's episode; for a
    system without one, FOREVER if its strategy has a certified invariant set (else nothing could be proven safe
    for ever), and otherwise its ``undiscounted_horizon`` (or 100 steps), with a note that says so."""
    h = hz.resolve(horizon, system)
    if horizon is not EPISODE or h is not FOREVER:
        return h, None
    if strategy_for(system, cache).invariant_set() is not None:
        return h, None
    steps = int(system.undiscounted_horizon or 100)
    return steps, (f"{system.name} has no episode and no certified invariant set, so no state can be proven safe "
                   f"for ever; the certified verdicts are for {steps} steps")


__all__ = ["AuditReport", "AuditSettings", "audit", "audit_horizon", "check_truth", "grid_agreement", "load_truths",
           "run_audit", "verdict_slice"]
