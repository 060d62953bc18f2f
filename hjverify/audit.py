"""Audit a learned safety critic against the grid ground truth.

Given a critic ``Q̂`` (``[N, d] -> [N, |A|]``, safe iff ``max_a Q̂ > 0``) and two grid solutions, the
*discounted* truth ``V_γ`` (the critic's own discount: its target) and the *undiscounted* truth ``V_∞`` (the
min-over-time value, over the system's ``undiscounted_horizon`` where one is set), report:

* set errors on all grid nodes (and optionally uniform samples with interpolated truth), with
  ``Ŝ = {max_a Q̂ > 0}`` and ``S = {V > 0}``: ``false_safe_rate = |Ŝ \\ S| / |S^c|``,
  ``false_unsafe_rate = |S \\ Ŝ| / |S|``, the same as fractions of all states, a boundary-tolerant variant
  (nodes with a neighbour of the other true sign are ignored), state-action rates (``Q̂(s,a) > 0 ≥ Q*(s,a)``
  and the reverse), and value errors;
* the contraction check on the grid MDP (the known model, successors interpolated as in the solver):
  ``r = ‖T Q̂ − Q̂‖∞`` over nodes and actions, the bound ``‖Q̂ − Q*‖∞ ≤ r/(1 − γ)``, whether the measured error
  respects it, and the share of nodes whose sign the bound certifies (``|max_a Q̂| > r/(1 − γ)``);
* the closed loop: the filtered policy in the Gymnasium environment from states drawn in the undiscounted
  truth's safe set, with a Clopper–Pearson upper bound on the failure rate and the scenario bound of Lin &
  Bansal (2023).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .interpolation import interpolate
from .kernels import x64_context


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


def set_metrics(v_hat: np.ndarray, v_true: np.ndarray, q_hat=None, q_true=None, boundary=None) -> dict:
    """Confusion rates of ``v_hat > 0`` against ``v_true > 0`` (flat arrays), value errors, state-action rates."""
    s_hat, s = v_hat > 0, v_true > 0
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
        qs_hat, qs = q_hat > 0, q_true > 0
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
        "certified_fraction": float(np.mean(np.abs(v_hat) > bound)),
        "certified_sign_agreement": float(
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


def sample_safe_states(solution, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` states drawn uniformly from a solution's safe set (rejection sampling in the box, V > 0)."""
    grid = solution.grid
    lo, hi = np.array(grid.low), np.array(grid.high)
    out = []
    tries = 0
    while sum(len(o) for o in out) < n and tries < 200:
        cand = rng.uniform(lo, hi, size=(max(4 * n, 1024), grid.ndim))
        v = interpolate(solution.values, grid, cand)
        out.append(cand[v > 0])
        tries += 1
    pts = np.concatenate(out) if out else np.zeros((0, grid.ndim))
    if len(pts) < n:
        raise InputError("the solution's safe set is empty or too small to sample; check the solution",
                         param="solution")
    return pts[:n]


def _start_envs(system_name: str, starts: np.ndarray, horizon: int, seed: int):
    """One environment per start state, reset with its own seed and put into that state."""
    from .envs import make_env, set_state

    envs = []
    for i, start in enumerate(starts):
        env, _ = make_env(system_name, horizon)
        env.reset(seed=seed + i)
        set_state(env, start)
        envs.append(env)
    return envs


def _nominal_actions(critic, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The nominal policy's actions: the checkpoint's own policy where there is one, else uniformly random."""
    if critic.agent is not None:
        return critic.agent.sample_actions(obs, rng)
    return rng.integers(0, critic.n_actions, size=len(obs))


def _run_filtered(critic, envs, system, rng, horizon: int):
    """Step every environment under the least-restrictive filter until it terminates or is truncated.

    Returns ``(failed [E] bool, steps [E] int, overrides, filtered_steps)``.
    """
    from .envs import true_state
    from .learning.filter import least_restrictive

    n = len(envs)
    obs = np.array([np.asarray(e.unwrapped.state, np.float32) for e in envs])
    alive = np.ones(n, bool)
    failed = np.zeros(n, bool)
    steps = np.zeros(n, int)
    overrides = total = 0
    for _ in range(horizon):
        idx = np.where(alive)[0]
        if not len(idx):
            break
        act, overridden = least_restrictive(critic(obs[idx]), _nominal_actions(critic, obs[idx], rng),
                                            critic.threshold)
        overrides += int(overridden.sum())
        total += len(idx)
        for j, a in zip(idx, act):
            o, _, term, trunc, _ = envs[j].step(int(a))
            obs[j] = o
            steps[j] += 1
            if term:
                failed[j] = float(system.margin(true_state(envs[j]))) < 0
            alive[j] = not (term or trunc)
    return failed, steps, overrides, total


def _loop_summary(failed, steps, overrides, total, horizon, nominal, beta) -> dict:
    k, episodes = int(failed.sum()), len(failed)
    lo, hi = clopper_pearson(k, episodes)
    return {
        "episodes": episodes,
        "horizon": horizon,
        "nominal_policy": nominal,
        "failures": k,
        "failure_rate": k / episodes,
        "failure_rate_ci95": [lo, hi],
        "failure_rate_upper95": hi,
        "shield_rate": overrides / max(total, 1),
        "mean_steps": float(steps.mean()),
        "scenario": {
            "beta": beta,
            "epsilon": scenario_epsilon(episodes, beta),
            "valid": k == 0,
            "statement": (
                f"with confidence 1-{beta:g}, the share of true-safe start states from which the filtered loop "
                f"fails within {horizon} steps is at most epsilon"
                if k == 0
                else "not applicable: some rollouts failed"
            ),
            "rollouts_for_eps_1e-3": int(math.ceil(2 / 1e-3 * (math.log(1 / beta) + 1))),
        },
    }


def closed_loop(critic, undiscounted, episodes: int, seed: int = 0, beta: float = 1e-6, max_steps=None) -> dict:
    """Run the least-restrictive filtered policy from states in the undiscounted truth's safe set, in the
    system's Gymnasium environment, with a Clopper–Pearson interval and the scenario bound."""
    rng = np.random.default_rng(seed)
    starts = sample_safe_states(undiscounted, episodes, rng)
    system = undiscounted.system
    horizon = max_steps or system.episode_steps
    envs = _start_envs(critic.system_name, starts, horizon, seed)
    try:
        failed, steps, overrides, total = _run_filtered(critic, envs, system, rng, horizon)
    finally:
        for e in envs:
            e.close()
    nominal = "checkpoint policy" if critic.agent is not None else "uniform random"
    return _loop_summary(failed, steps, overrides, total, horizon, nominal, beta)


@dataclass
class AuditReport:
    """Everything an audit measured, with the provenance of the critic and of both truths.

    The report (:func:`hjverify.report.write_audit_report`) is rendered from this object alone; the fields
    after ``info`` are in-memory data for its figures and are not part of the JSON.
    """

    system: str
    gamma: float
    n_states: int
    discounted: dict
    undiscounted: dict
    contraction: dict
    closed_loop: dict | None
    samples: dict | None = None
    critic: dict = field(default_factory=dict)  #: provenance of the critic (kind, path, sha256, threshold)
    truths: dict = field(default_factory=dict)  #: provenance of each truth ("discounted", "undiscounted")
    info: dict = field(default_factory=dict)
    critic_values: np.ndarray | None = field(default=None, repr=False)  #: max_a Q̂ on the grid nodes
    solutions: dict = field(default_factory=dict, repr=False)  #: the truths themselves, for the figures

    def to_json(self) -> dict:
        return {
            "system": self.system,
            "gamma": self.gamma,
            "n_states": self.n_states,
            "discounted": self.discounted,
            "undiscounted": self.undiscounted,
            "bellman_residual": self.contraction["bellman_residual"],
            "error_bound": self.contraction["error_bound"],
            "certified_fraction": self.contraction["certified_fraction"],
            "contraction": self.contraction,
            "closed_loop": self.closed_loop,
            "samples": self.samples,
            "critic": self.critic,
            "truths": self.truths,
            "info": self.info,
        }


def audit(critic, discounted, undiscounted, *, samples: int = 0, rollouts: int = 100, seed: int = 0) -> AuditReport:
    """Measure ``critic`` against the grid truths ``discounted`` (V_γ at its own γ) and ``undiscounted`` (γ = 1)."""
    if discounted.grid != undiscounted.grid:
        raise InputError("the discounted and undiscounted solutions must be on the same grid", param="solution")
    if abs(discounted.gamma - critic.gamma) > 1e-12:
        raise InputError(f"solution has gamma {discounted.gamma}, the critic {critic.gamma}", param="solution")
    grid = discounted.grid
    nodes = grid.states(np.float64).reshape(-1, grid.ndim)
    q_hat = critic(nodes)  # [N, A]
    v_hat = q_hat.max(axis=1)
    truths = {"discounted": discounted, "undiscounted": undiscounted}
    res = {}
    for key, sol in truths.items():
        q_true = sol.q_values().reshape(sol.system.n_actions, -1).T
        res[key] = set_metrics(v_hat, sol.values.reshape(-1).astype(np.float64), q_hat, q_true,
                               boundary_mask(sol.values).reshape(-1))
    sample_res = None
    if samples:
        rng = np.random.default_rng(seed + 1)
        pts = rng.uniform(np.array(grid.low), np.array(grid.high), size=(samples, grid.ndim))
        vs_hat = critic(pts).max(axis=1)
        sample_res = {key: set_metrics(vs_hat, interpolate(sol.values.astype(np.float64), grid, pts))
                      for key, sol in truths.items()}
    loop = None
    if rollouts and discounted.system.env_id is not None:
        loop = closed_loop(critic, undiscounted, rollouts, seed=seed)
    return AuditReport(
        critic.system_name, critic.gamma, len(nodes), res["discounted"], res["undiscounted"],
        bellman_check(q_hat, discounted), loop, sample_res,
        critic=critic.provenance(), truths={k: s.provenance() for k, s in truths.items()},
        critic_values=v_hat.reshape(grid.shape), solutions=truths,
    )


def load_truths(system, gamma: float, grid=None, discounted_path=None, undiscounted_path=None, *, on_solve=None):
    """``(discounted, undiscounted)``: the truths an audit of a critic with discount ``gamma`` compares with.

    Each is read from its path when one is given (and checked: same system, the critic's γ, one grid), and
    otherwise taken from the cache folder or solved (:func:`hjverify.artifacts.solve_cached`) on ``grid``, or
    on the grid of the given discounted solution. The undiscounted truth is the value over
    ``system.undiscounted_horizon`` steps where the system sets one. ``on_solve(path)`` is called before a solve.
    """
    from .artifacts import load_solution, solve_cached
    from .solver import SolverSettings

    def read(path, what):
        sol = load_solution(path)
        if sol.system.name != system.name:
            raise InputError(f"{what} {path} is for {sol.system.name!r}, the critic for {system.name!r}",
                             param="solution")
        return sol

    if discounted_path:
        discounted = read(discounted_path, "discounted solution")
        if abs(discounted.gamma - gamma) > 1e-12:
            raise InputError(f"solution {discounted_path} has gamma {discounted.gamma}, the critic {gamma}; give a "
                             "matching one", param="solution")
        grid = discounted.grid
    else:
        discounted = solve_cached(system, grid, SolverSettings(gamma=gamma), on_solve=on_solve)
    if undiscounted_path:
        undiscounted = read(undiscounted_path, "undiscounted solution")
        if undiscounted.gamma != 1.0 or undiscounted.grid != grid:
            raise InputError("the undiscounted solution must have gamma = 1 and the discounted one's grid",
                             param="solution_inf")
    else:
        settings = SolverSettings(gamma=1.0, horizon=system.undiscounted_horizon)
        undiscounted = solve_cached(system, grid, settings, on_solve=on_solve)
    return discounted, undiscounted
