"""Audit a learned safety critic: what is certain first, grid comparisons after.

A critic ``Q̂`` (``[N, d] -> [N, |A|]``) calls a state safe iff ``max_a Q̂(s, a) > threshold``. The audit reports:

* **certified rates** — on a certified state sample inside the constraint set (:mod:`hjverify.certify`), the
  false-safe rate (critic-safe among the truly unsafe) and the false-unsafe rate, each as an interval
  ``[lower, upper]`` over every possible truth of the undecided states, and the undecided share;
* **the closed loop** — the least-restrictive filter with the critic, in the system's Gymnasium environment, from
  the environment's reset distribution, from certified-safe states and from the critic's own safe set, under the
  checkpoint's policy and a uniformly random one; in the same run, with the same starts and nominal seeds, the
  exact grid ``Q_γ`` behind the same filter and the certified shield (:class:`hjverify.SafetyShield`). Each row:
  failures, rate, Clopper–Pearson interval, shield rate, mean episode length, and for zero failures the bound
  ``ln(1/β)/N`` beside the scenario bound of Lin & Bansal (2023);
* **agreement with the grid values** — with ``V_γ`` (the critic's target) and the undiscounted (horizon) value on
  the grid nodes inside the constraint set, each beside the grid's own accuracy measured against the certificate;
* **the contraction check** on the grid MDP: ``r = ‖T Q̂ − Q̂‖∞``, the bound ``r/(1 − γ)`` and the share of nodes
  whose sign (for the grid MDP) it fixes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .kernels import x64_context
from .safeio import check_interrupt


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


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    from scipy.stats import beta

    a = 1 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def scenario_epsilon(n: int, beta: float) -> float:
    """ε with ``n = ⌈(2/ε)(ln(1/β) + 1)⌉`` (Lin & Bansal 2023): valid when none of the n rollouts fails."""
    return 2.0 * (math.log(1.0 / beta) + 1.0) / n if n else float("inf")




# ---------------------------------------------------------------------------------------------------------
# The truths: checked before use


ANY_HORIZON = object()  #: for :func:`check_truth`: accept whatever horizon the solution has


def check_truth(sol, system, gamma: float, horizon, what: str, allow_unconverged: bool = False) -> list[str]:
    """Refuse a solution that is not the truth it is used as: another system or parameters, another γ or
    horizon, a grid outside the system's domain, non-finite or non-float values, or (unless
    ``allow_unconverged``) an iteration stopped before its stop rule. Returns warnings (an empty safe set is a
    computed answer, not an error, but it is reported)."""
    if sol.system.describe() != system.describe():
        raise InputError(f"{what} {sol.source or ''} is for {sol.system!r}, the critic for {system!r}",
                         param="solution")
    if abs(sol.gamma - gamma) > 1e-12:
        raise InputError(f"{what} {sol.source or ''} has gamma {sol.gamma}, expected {gamma}", param="solution")
    if horizon is not ANY_HORIZON and sol.horizon != horizon:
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


def load_truths(system, gamma: float, grid=None, discounted_path=None, undiscounted_path=None, *, on_solve=None,
                allow_unconverged: bool = False):
    """``(discounted, undiscounted)``: the grid truths an audit of a critic with discount ``gamma`` compares with.

    Each is read from its path when one is given, otherwise taken from the cache folder or solved
    (:func:`hjverify.artifacts.solve_cached`) on ``grid`` (or the given discounted solution's grid); both are
    checked with :func:`check_truth`. The undiscounted truth is the value over ``system.undiscounted_horizon``
    steps where the system sets one. ``on_solve(path)`` is called before a solve.
    """
    from .artifacts import load_solution, solve_cached
    from .solver import SolverSettings

    if discounted_path:
        discounted = load_solution(discounted_path)
        grid = discounted.grid
    else:
        discounted = solve_cached(system, grid, SolverSettings(gamma=gamma), on_solve=on_solve)
    check_truth(discounted, system, gamma, None, "discounted solution", allow_unconverged)
    horizon = system.undiscounted_horizon
    if undiscounted_path:
        undiscounted = load_solution(undiscounted_path)
    else:
        undiscounted = solve_cached(system, grid, SolverSettings(gamma=1.0, horizon=horizon), on_solve=on_solve)
    if undiscounted.grid != grid:
        raise InputError("the undiscounted solution must be on the discounted one's grid", param="solution_inf")
    check_truth(undiscounted, system, 1.0, horizon, "undiscounted solution", allow_unconverged)
    return discounted, undiscounted


# ---------------------------------------------------------------------------------------------------------
# The certified sample and the rates against it


def audit_states(system, n: int, seed: int = 0) -> np.ndarray:
    """``n`` states uniform in the system's sample box and inside the constraint set (``g ≥ 0``)."""
    rng = np.random.default_rng(seed)
    low, high = system.sample_box()
    out, have = [], 0
    for _ in range(1000):
        cand = rng.uniform(low, high, size=(max(2 * n, 256), system.state_dim))
        keep = cand[np.asarray(system.margin(cand)) >= 0]
        out.append(keep)
        have += len(keep)
        if have >= n:
            break
    return np.concatenate(out)[:n]


def certified_sample(system, n: int, seed: int = 0, horizon="default", *, on_certify=None):
    """The certificate of :func:`audit_states`, from the cache folder when it is there, else certified and cached."""
    from .artifacts import grids_folder, load_certificate, load_or_compute, save_certificate
    from .certify import certify
    from .certify.core import resolve_horizon

    h = resolve_horizon(system, horizon)
    states = audit_states(system, n, seed)
    path = grids_folder() / f"{system.name}_audit_h{'inf' if h is None else h}_n{n}_seed{seed}.npz"

    def accept(cert):
        return cert.system.describe() == system.describe() and cert.horizon == h and np.array_equal(cert.states,
                                                                                                   states)

    return load_or_compute(path, load_certificate, accept, lambda: certify(system, states, h), save_certificate,
                           on_certify)


def _rate_interval(a: int, b: int, u_same: int, u_other: int) -> dict:
    """Bounds of ``(a + x)/(b + y)`` over the truths of the undecided states: ``a`` errors among ``b`` certified
    cases; ``u_same`` undecided states the critic labels as the error would, ``u_other`` the others."""
    lower = a / (b + u_other) if b + u_other else float("nan")
    upper = (a + u_same) / (b + u_same) if b + u_same else float("nan")
    return {"lower": lower, "upper": upper}


def certified_rates(critic_safe: np.ndarray, cert) -> dict:
    """The critic's verdicts (``critic_safe`` per certified state) against the certificate."""
    from .certify import SAFE, UNDECIDED, UNSAFE

    v = cert.verdict
    cs = np.asarray(critic_safe, bool)
    n_safe, n_unsafe, n_und = int(np.sum(v == SAFE)), int(np.sum(v == UNSAFE)), int(np.sum(v == UNDECIDED))
    fs = int(np.sum(cs & (v == UNSAFE)))
    fu = int(np.sum(~cs & (v == SAFE)))
    und_cs, und_cu = int(np.sum(cs & (v == UNDECIDED))), int(np.sum(~cs & (v == UNDECIDED)))
    return {
        "horizon": cert.horizon, "n": cert.n, "safe": n_safe, "unsafe": n_unsafe, "undecided": n_und,
        "undecided_share": n_und / cert.n if cert.n else float("nan"),
        "false_safe_rate": _rate_interval(fs, n_unsafe, und_cs, und_cu),
        "false_unsafe_rate": _rate_interval(fu, n_safe, und_cu, und_cs),
        "critic_safe_share": float(np.mean(cs)) if cert.n else float("nan"),
        "counts": {"critic_safe_certified_unsafe": fs, "critic_unsafe_certified_safe": fu,
                   "critic_safe_certified_safe": int(np.sum(cs & (v == SAFE))),
                   "critic_unsafe_certified_unsafe": int(np.sum(~cs & (v == UNSAFE))),
                   "critic_safe_undecided": und_cs, "critic_unsafe_undecided": und_cu},
        "certificate": {"path": cert.source, "sha256": cert.sha256},
    }


# ---------------------------------------------------------------------------------------------------------
# The closed loop


def _starts(kind: str, system, critic, cert, n: int, rng: np.random.Generator, seed: int) -> np.ndarray:
    """``n`` start states of one kind: the environment's reset distribution, certified-safe states, or states of
    the critic's own safe set inside the constraint set."""
    from .certify import SAFE
    from .envs import make_env, true_state

    if kind == "reset":
        env, _ = make_env(system.name)
        out = []
        for i in range(n):
            env.reset(seed=seed + i)
            out.append(true_state(env))
        env.close()
        return np.array(out)
    if kind == "certified safe":
        idx = np.flatnonzero(cert.verdict == SAFE)
        return cert.states[rng.choice(idx, size=n, replace=len(idx) < n)] if len(idx) else np.zeros((0, system.state_dim))
    low, high = system.sample_box()
    found = []
    for _ in range(200):
        cand = rng.uniform(low, high, size=(max(8 * n, 1024), system.state_dim))
        cand = cand[np.asarray(system.margin(cand)) >= 0]
        found.append(cand[critic(cand).max(axis=1) > critic.threshold])
        if sum(len(f) for f in found) >= n:
            break
    return np.concatenate(found)[:n]


def _nominal(kind: str, critic, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if kind == "checkpoint policy":
        return critic.agent.sample_actions(obs, rng)
    return rng.integers(0, critic.n_actions, size=len(obs))


def _run_filtered(system, q_fn, threshold: float, starts, nominal: str, critic, seed: int, horizon: int):
    """Episodes under the least-restrictive filter on ``q_fn``; returns ``(failed, steps, overrides, total)``."""
    from .envs import make_env, set_state, true_state
    from .learning.filter import least_restrictive

    n = len(starts)
    envs = []
    for i, s in enumerate(starts):
        env, _ = make_env(system.name, horizon)
        env.reset(seed=seed + i)
        set_state(env, s)
        envs.append(env)
    rng = np.random.default_rng(seed)
    obs = np.array([np.asarray(true_state(e), np.float32) for e in envs])
    alive, failed, steps = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int)
    overrides = total = 0
    for _ in range(horizon):
        idx = np.flatnonzero(alive)
        if not len(idx):
            break
        act, over = least_restrictive(q_fn(obs[idx]), _nominal(nominal, critic, obs[idx], rng), threshold)
        overrides += int(over.sum())
        total += len(idx)
        for j, a in zip(idx, act):
            o, _, term, trunc, _ = envs[j].step(int(a))
            obs[j] = o
            steps[j] += 1
            if term:
                failed[j] = bool(system.margin(true_state(envs[j])) < 0)
            alive[j] = not (term or trunc)
    for e in envs:
        e.close()
    return failed, steps, overrides, total


def _run_shield(system, starts, nominal: str, critic, seed: int, horizon: int):
    """Episodes under the certified shield with the same starts and nominal seeds."""
    import gymnasium as gym

    from .shield import SafetyShield

    env = SafetyShield(gym.make(system.env_id, max_episode_steps=horizon))
    rng = np.random.default_rng(seed)
    n = len(starts)
    failed, steps = np.zeros(n, bool), np.zeros(n, int)
    overrides = total = 0
    for i, s in enumerate(starts):
        obs, _ = env.reset(seed=seed + i, options={"state": s})
        done = False
        while not done:
            a = int(_nominal(nominal, critic, np.asarray(obs, np.float32)[None], rng)[0])
            obs, _, term, trunc, info = env.step(a)
            steps[i] += 1
            total += 1
            overrides += info["shield"]["overridden"]
            failed[i] |= bool(term)
            done = term or trunc
    env.close()
    return failed, steps, overrides, total


def _row(filter_name, starts_name, nominal, failed, steps, overrides, total, beta) -> dict:
    n, k = len(failed), int(np.sum(failed))
    lo, hi = clopper_pearson(k, n) if n else (float("nan"), float("nan"))
    row = {"filter": filter_name, "starts": starts_name, "nominal": nominal, "episodes": n, "failures": k,
           "failure_rate": k / n if n else float("nan"), "failure_rate_ci95": [lo, hi],
           "shield_rate": overrides / max(total, 1), "mean_length": float(np.mean(steps)) if n else float("nan")}
    if n and k == 0:
        row["zero_failure_bound"] = math.log(1.0 / beta) / n
        row["scenario_epsilon"] = scenario_epsilon(n, beta)
    return row


def closed_loop(critic, discounted, cert, episodes: int, seed: int = 0, beta: float = 1e-6,
                filters=("critic", "grid Q_gamma", "certified shield")) -> dict:
    """The closed-loop table: every start kind × nominal policy × filter, with the same starts and seeds."""
    from .critics import grid_critic

    system = discounted.system
    horizon = system.episode_steps
    grid_q = grid_critic(discounted)
    nominals = (["checkpoint policy"] if critic.agent is not None else []) + ["uniform random"]
    rows, counts = [], {}
    for s_i, starts_name in enumerate(("reset", "certified safe", "critic safe")):
        starts = _starts(starts_name, system, critic, cert, episodes, np.random.default_rng(seed + 7919 * s_i), seed)
        counts[starts_name] = len(starts)
        if not len(starts):
            continue
        for nominal in nominals:
            check_interrupt()
            run_seed = seed + 1000 * s_i
            if "critic" in filters:
                rows.append(_row("critic", starts_name, nominal,
                                 *_run_filtered(system, critic, critic.threshold, starts, nominal, critic, run_seed,
                                                horizon), beta))
            if "grid Q_gamma" in filters:
                rows.append(_row("grid Q_gamma", starts_name, nominal,
                                 *_run_filtered(system, grid_q, critic.threshold, starts, nominal, critic, run_seed,
                                                horizon), beta))
            if "certified shield" in filters:
                rows.append(_row("certified shield", starts_name, nominal,
                                 *_run_shield(system, starts, nominal, critic, run_seed, horizon), beta))
    return {"episodes": episodes, "horizon": horizon, "beta": beta, "threshold": critic.threshold,
            "start_counts": counts, "rows": rows}


# ---------------------------------------------------------------------------------------------------------
# The report object and the audit


@dataclass
class AuditReport:
    """Everything an audit measured, with the provenance of the critic, the truths and the certificate.

    :func:`hjverify.report.write_audit_report` renders it alone; the fields after ``info`` are in-memory data for
    the figures and are not part of the JSON.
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
    critic_fn: object = field(default=None, repr=False)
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


def grid_agreement(v_hat_nodes, q_hat_nodes, sol, cert, threshold: float) -> dict:
    """Agreement of the critic with one grid value on the nodes inside the constraint set, and that grid's own
    accuracy against the certificate."""
    from .certify.validate import validate

    inside = sol.margin.reshape(-1) >= 0
    q_true = sol.q_values().reshape(sol.system.n_actions, -1).T
    m = set_metrics(v_hat_nodes[inside], sol.values.reshape(-1)[inside].astype(np.float64), q_hat_nodes[inside],
                    q_true[inside], boundary_mask(sol.values).reshape(-1)[inside], threshold)
    val = validate(sol, certificate=cert)
    m["grid_accuracy"] = {"positive": val["positive"], "nonpositive": val["nonpositive"]}
    return m


def verdict_slice(system, critic, n: int = 41, horizon="default") -> dict:
    """Certified verdicts and the critic's ``max_a Q̂`` on an ``n × n`` grid of the system's verdict slice (inside
    its sample box), for the audit's picture."""
    from .certify import certify

    (i, j), fixed = system.verdict_slice
    low, high = system.sample_box()
    u, v = np.meshgrid(np.linspace(low[i], high[i], n), np.linspace(low[j], high[j], n), indexing="ij")
    states = np.zeros((n * n, system.state_dim))
    states[:, i], states[:, j] = u.reshape(-1), v.reshape(-1)
    for k, val in fixed.items():
        states[:, k] = val
    cert = certify(system, states, horizon)
    return {"axes": [i, j], "fixed": {str(k): v for k, v in fixed.items()}, "n": n, "horizon": cert.horizon,
            "states": states, "verdict": cert.verdict, "critic": critic(states).max(axis=1)}


def audit(critic, discounted, undiscounted, certificate, *, rollouts: int = 100, seed: int = 0,
          allow_unconverged: bool = False, slice_points: int = 41) -> AuditReport:
    """Measure ``critic`` against ``certificate`` (certified states inside the constraint set), in the closed
    loop, and against the grid truths ``discounted`` (V_γ at its own γ) and ``undiscounted`` (γ = 1)."""
    system = discounted.system
    if discounted.grid != undiscounted.grid:
        raise InputError("the discounted and undiscounted solutions must be on the same grid", param="solution")
    if abs(discounted.gamma - critic.gamma) > 1e-12:
        raise InputError(f"solution has gamma {discounted.gamma}, the critic {critic.gamma}", param="solution")
    if certificate.system.describe() != system.describe():
        raise InputError("the certificate is for another system or other parameters", param="certificate")
    warnings = (check_truth(discounted, system, critic.gamma, None, "discounted truth", allow_unconverged)
                + check_truth(undiscounted, system, 1.0, ANY_HORIZON, "undiscounted truth", allow_unconverged))
    thr = float(critic.threshold)
    certified = certified_rates(critic(certificate.states).max(axis=1) > thr, certificate)
    grid = discounted.grid
    nodes = grid.states(np.float64).reshape(-1, grid.ndim)
    q_hat = critic(nodes)
    v_hat = q_hat.max(axis=1)
    truths = {"discounted": discounted, "undiscounted": undiscounted}
    agreement = {k: grid_agreement(v_hat, q_hat, sol, certificate, thr) for k, sol in truths.items()}
    loop = None
    if rollouts and system.env_id is not None:
        loop = closed_loop(critic, discounted, certificate, rollouts, seed=seed)
    contraction = bellman_check(q_hat, discounted)
    picture = verdict_slice(system, critic, slice_points, certificate.horizon) if slice_points else None
    return AuditReport(
        system.name, critic.gamma, thr, certified, loop, agreement, contraction,
        critic=critic.provenance(), truths={k: s.provenance() for k, s in truths.items()},
        allow_unconverged=allow_unconverged,
        info={"nodes": len(nodes), "nodes_inside_constraints": int(np.sum(discounted.margin >= 0)),
              "truth_warnings": warnings},
        critic_values=v_hat.reshape(grid.shape), solutions=truths, certificate=certificate, critic_fn=critic,
        verdict_slice=picture,
    )
