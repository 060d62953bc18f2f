"""The closed loop: episodes in a system's Gymnasium environment behind a filter, from chosen starts.

:func:`start_states` draws the starts (the reset distribution, certified-safe states, the critic's own safe set);
:func:`run_filtered` runs the least-restrictive filter on any Q function, :func:`run_shield` the certified shield
with the same starts and nominal seeds; :func:`closed_loop` is the audit's table of every start kind × nominal
policy × filter, each row with its Clopper–Pearson interval and, for zero failures, the bound ``ln(1/β)/N`` beside
the scenario bound of Lin & Bansal (2023). Training's closed-loop threshold check and the experiment use the same
functions.
"""

from __future__ import annotations

import numpy as np

from ..certify import SAFE, UNDECIDED, UNSAFE, certify_states, strategy_for
from ..certify.core import in_domain
from ..entrypoints import load
from ..errors import InputError
from ..safeio import check_interrupt
from ..stats import clopper_pearson, scenario_epsilon, zero_failure_bound
from ..systems.env import env_link
from .critics import grid_critic
from .filter import least_restrictive
from .shield import SafetyShield


def start_states(kind: str, system, critic, cert, n: int, rng: np.random.Generator, seed: int) -> np.ndarray:
    """``n`` start states of one kind: ``"reset"`` (the environment's reset distribution, reset seeds ``seed``,
    ``seed + 1``, …), ``"certified safe"`` (drawn from ``cert``'s safe states) or ``"critic safe"`` (uniform in the
    sample box, inside the constraint set, where the critic says safe)."""
    if kind == "reset":
        link = env_link(system)
        env = link.make()
        out = []
        for i in range(n):
            env.reset(seed=seed + i)
            out.append(link.state(env))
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


def nominal_actions(kind: str, critic, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The nominal policy's actions: ``"checkpoint policy"`` (the critic's agent), ``"uniform random"``, or one of
    the system's own (:attr:`System.nominal_policies`, e.g. the kart's ``"mpc racing"``)."""
    if kind == "checkpoint policy":
        return critic.agent.sample_actions(obs, rng)
    if kind == "uniform random":
        return rng.integers(0, critic.n_actions, size=len(obs))
    return nominal_policy(critic.system, kind)(obs)


_POLICIES: dict = {}


def nominal_policy(system, kind: str):
    """The system's nominal policy ``kind``, built once per process."""
    refs = type(system).nominal_policies
    if kind not in refs:
        known = ", ".join(["uniform random", "checkpoint policy", *refs])
        raise InputError(f"nominal policy {kind!r} is not one of {system.name}'s: {known}", param="nominal")
    key = (system.name, repr(system.describe()), kind)
    if key not in _POLICIES:
        _POLICIES[key] = load(refs[kind], "nominal policy")(system)
    return _POLICIES[key]


def run_filtered(system, q_fn, threshold: float, starts, nominal: str, critic, seed: int, horizon: int,
                 returns: list | None = None, record: list | None = None):
    """Episodes from ``starts`` under the least-restrictive filter on ``q_fn`` (``[N, d] -> [N, A]``) with the
    nominal policy ``nominal`` (of ``critic``); returns ``(failed, steps, overrides, total steps)``. ``returns``,
    if given, receives each episode's return (e.g. the kart's progress in metres); ``record``, if given, each
    episode's states ``[T + 1, d]`` (the environment's, float64) and which of its steps were overridden
    (:func:`failure_steps` reads them); ``threshold = -inf`` is no filter."""
    n = len(starts)
    link = env_link(system)
    envs, obs = [], []
    for i, s in enumerate(starts):
        env = link.make(horizon)
        env.reset(seed=seed + i)
        obs.append(link.set_state(env, s))
        envs.append(env)
    rng = np.random.default_rng(seed)
    obs = np.array(obs, np.float32).reshape(n, -1)
    alive, failed, steps, ret = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int), np.zeros(n)
    overrides = total = 0
    paths = [([link.state(e)], []) for e in envs] if record is not None else None
    for _ in range(horizon):
        check_interrupt()
        idx = np.flatnonzero(alive)
        if not len(idx):
            break
        nom = nominal_actions(nominal, critic, obs[idx], rng)
        if threshold == -np.inf:  # no filter: the nominal actions as they are (the critic is not evaluated)
            act, over = nom, np.zeros(len(idx), bool)
        else:
            act, over = least_restrictive(q_fn(obs[idx]), nom, threshold)
        overrides += int(over.sum())
        total += len(idx)
        for j, a, o in zip(idx, act, over):
            obs[j], r, failed[j], done = link.step(envs[j], int(a))
            ret[j] += r
            steps[j] += 1
            alive[j] = not done
            if paths is not None:
                paths[j][0].append(link.state(envs[j]))
                paths[j][1].append(bool(o))
    for e in envs:
        e.close()
    if returns is not None:
        returns.extend(ret.tolist())
    if record is not None:
        record.extend({"states": np.array(p[0], np.float64), "overridden": np.array(p[1], bool),
                       "failed": bool(f)} for p, f in zip(paths, failed))
    return failed, steps, overrides, total


def failure_steps(system, record: list, horizon: int, cache=None, limit: int = 30, strategy=None) -> dict:
    """Where the failed episodes of ``record`` (:func:`run_filtered`'s) went wrong: for up to ``limit`` of them, a
    step from a state certified safe for ``horizon`` steps to one certified unsafe (found by bisection between
    the certified-safe start and the failed end, a certification per episode and round) — taken on a *trusted*
    step (the nominal action kept) or a *fallback* step (overridden: the critic's own best action). A failure
    whose start is not certified safe, or whose bisection ends at an undecided state, is *unattributed*.
    ``strategy``: the system's certification strategy, built once (default: on ``cache``)."""
    failed = [r for r in record if r["failed"]][:limit]
    out = {"examined": len(failed), "trusted": 0, "fallback": 0, "unattributed": 0}
    if not failed:
        return out

    def safe(states):  # verdicts; a state outside the certifier's domain is undecided
        x = np.array(states, np.float64)
        inside = in_domain(system, x)
        v = np.full(len(x), UNDECIDED)
        if inside.any():
            v[inside] = certify_states(system, x[inside], horizon, resources=cache, strategy=strategy).verdict
        return v

    ok = safe([r["states"][0] for r in failed]) == SAFE
    lo = np.zeros(len(failed), int)  # certified safe
    hi = np.array([len(r["states"]) - 1 for r in failed])  # not certified safe: the failed end, at first
    hi_verdict = np.full(len(failed), UNSAFE)
    live = np.flatnonzero(ok)
    while len(wide := live[hi[live] - lo[live] > 1]):
        mid = (lo[wide] + hi[wide]) // 2
        v = safe([failed[i]["states"][m] for i, m in zip(wide, mid)])
        up = v == SAFE
        lo[wide[up]] = mid[up]
        hi[wide[~up]], hi_verdict[wide[~up]] = mid[~up], v[~up]
    out["unattributed"] = int(np.sum(~ok) + np.sum(ok & (hi_verdict != UNSAFE)))
    for i in live[hi_verdict[live] == UNSAFE]:
        out["fallback" if failed[i]["overridden"][lo[i]] else "trusted"] += 1
    return out


def run_shield(system, starts, nominal: str, critic, seed: int, horizon: int, cache=None, witnesses=None,
               strategy=None, returns: list | None = None):
    """Episodes under the certified shield (:class:`.shield.SafetyShield`) with the same starts and nominal seeds
    as :func:`run_filtered`: the episodes advance in lockstep and each step's nominal actions are drawn for the
    episodes alive, in order. ``witnesses[i]`` (optional, e.g. a certificate's; None for none) is offered to
    start ``i``'s shield, which holds it only if its exact replay survives. ``strategy``: the system's, built
    once (default: on ``cache``). Returns ``(failed, steps, overrides, total steps)``."""
    strategy = strategy if strategy is not None else strategy_for(system, cache)
    link = env_link(system)
    n = len(starts)
    shields, obs = [], []
    for i, s in enumerate(starts):
        env = SafetyShield(link.make(horizon), strategy, system=system, cache=cache)
        options = {"state": s}
        if witnesses is not None and witnesses[i] is not None:
            options["witness"] = witnesses[i]
        obs.append(np.asarray(env.reset(seed=seed + i, options=options)[0], np.float32).reshape(-1))
        shields.append(env)
    rng = np.random.default_rng(seed)
    obs = np.array(obs, np.float32).reshape(n, -1)
    alive, failed, steps, ret = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, int), np.zeros(n)
    overrides = total = 0
    while alive.any():
        check_interrupt()
        idx = np.flatnonzero(alive)
        for j, a in zip(idx, nominal_actions(nominal, critic, obs[idx], rng)):
            o, r, term, trunc, info = shields[j].step(int(a))
            ret[j] += float(r)
            obs[j] = link.observation(shields[j], o)  # what the nominal policy sees, as in run_filtered
            steps[j] += 1
            total += 1
            overrides += info["shield"]["overridden"]
            failed[j] |= info["shield"]["failed"]
            alive[j] = not (term or trunc or info["shield"]["failed"])
    for e in shields:
        e.close()
    if returns is not None:
        returns.extend(ret.tolist())
    return failed, steps, overrides, total


def _row(filter_name, starts_name, nominal, failed, steps, overrides, total, beta, certified=None,
         only_certified=False, returns=None) -> dict:
    """One closed-loop row. ``certified``: which starts are certified safe for the episode; the row says how
    many, and with ``only_certified`` (the shield, which vouches only where it holds a witness) its failure count
    is over those starts alone, the others' failures reported beside it."""
    certified = np.ones(len(failed), bool) if certified is None else np.asarray(certified, bool)
    extra = {"certified_starts": int(certified.sum())}
    if only_certified:
        extra["uncertified_starts_failed"] = int(np.sum(failed[~certified]))
        failed, steps = failed[certified], steps[certified]
        returns = None if returns is None else np.asarray(returns)[certified]
    if returns is not None and len(returns):
        extra["mean_return"] = float(np.mean(returns))
    n, k = len(failed), int(np.sum(failed))
    lo, hi = clopper_pearson(k, n) if n else (float("nan"), float("nan"))
    row = {"filter": filter_name, "starts": starts_name, "nominal": nominal, "episodes": n, "failures": k,
           "failure_rate": k / n if n else float("nan"), "failure_rate_ci95": [lo, hi],
           "shield_rate": overrides / max(total, 1), "mean_length": float(np.mean(steps)) if n else float("nan"),
           **extra}
    if n and k == 0:
        row["zero_failure_bound"] = zero_failure_bound(n, beta)
        row["scenario_epsilon"] = scenario_epsilon(n, beta)
    return row


def _certify_starts(system, starts, horizon: int, cache, label: str):
    """The certificate of the starts, kept by a cache that keeps certificates (the next audit reads it)."""
    keep = getattr(cache, "certificate_of", None)
    if keep is not None:
        return keep(system, starts, horizon, "starts-" + label.replace(" ", "-"))
    return certify_states(system, starts, horizon, resources=cache)


def _witnesses(cert, starts, horizon: int):
    """``(certified [N] bool, witnesses)``: which ``starts`` ``cert`` proves safe for ``horizon`` steps and
    their witnesses (None where there is none; all None if the certificate is about another horizon)."""
    row = {cert.states[i].tobytes(): i for i in np.flatnonzero(cert.verdict == SAFE)}
    idx = [row.get(np.asarray(s, np.float64).tobytes()) for s in starts]
    certified = np.array([i is not None for i in idx], bool)
    usable = cert.horizon == horizon and cert.witness_actions is not None
    return certified, [cert.witness_actions[i] if usable and i is not None else None for i in idx]


def closed_loop(critic, discounted, cert, episodes: int, seed: int = 0, beta: float = 1e-6,
                filters=("critic", "grid Q_gamma", "certified shield"), cache=None, nominals_extra=(),
                extra_episodes: int | None = None) -> dict:
    """The closed-loop table: every start kind × nominal policy × filter, with the same starts and seeds. The
    starts of each kind are certified for the episode (the "certified safe" ones already are); every row says how
    many of its starts were certified, and the shield's row counts failures over those alone. Every row has the
    episodes' mean return. ``nominals_extra``: the system's own nominal policies (e.g. the kart's
    ``"mpc racing"``), run on the first ``extra_episodes`` starts of each kind, also with no filter at all."""
    system = discounted.system
    horizon = system.episode_steps
    grid_q = grid_critic(discounted)
    nominals = (["checkpoint policy"] if critic.agent is not None else []) + ["uniform random"] + list(nominals_extra)
    for kind in nominals_extra:
        nominal_policy(system, kind)  # an unknown name: refused before any episode
    strategy = strategy_for(system, cache) if "certified shield" in filters else None
    rows, counts = [], {}
    for s_i, starts_name in enumerate(("reset", "certified safe", "critic safe")):
        starts = start_states(starts_name, system, critic, cert, episodes, np.random.default_rng(seed + 7919 * s_i),
                              seed)
        counts[starts_name] = len(starts)
        if not len(starts):
            continue
        start_cert = cert if starts_name == "certified safe" else _certify_starts(system, starts, horizon, cache,
                                                                                    starts_name)
        certified, witnesses = _witnesses(start_cert, starts, horizon)
        for nominal in nominals:
            check_interrupt()
            run_seed = seed + 1000 * s_i
            extra = nominal in nominals_extra
            m = min(len(starts), extra_episodes or len(starts)) if extra else len(starts)
            st, cf, wt = starts[:m], certified[:m], witnesses[:m]
            for name in (["none"] if extra else []) + [f for f in ("critic", "grid Q_gamma") if f in filters]:
                q_fn, thr = {"none": (critic, -np.inf), "critic": (critic, critic.threshold),
                             "grid Q_gamma": (grid_q, critic.threshold)}[name]
                ret: list = []
                rec = [] if name != "none" else None
                rows.append(_row(name, starts_name, nominal,
                                 *run_filtered(system, q_fn, thr, st, nominal, critic, run_seed, horizon, ret, rec),
                                 beta, cf, returns=ret))
                if rec is not None:
                    strategy = strategy if strategy is not None else strategy_for(system, cache)
                    rows[-1]["failure_steps"] = failure_steps(system, rec, horizon, cache, strategy=strategy)
            if "certified shield" in filters:
                ret = []
                rows.append(_row("certified shield", starts_name, nominal,
                                 *run_shield(system, st, nominal, critic, run_seed, horizon, cache, wt, strategy, ret),
                                 beta, cf, only_certified=True, returns=ret))
    return {"episodes": episodes, "horizon": horizon, "beta": beta, "threshold": critic.threshold,
            "start_counts": counts, "rows": rows}


__all__ = ["closed_loop", "failure_steps", "nominal_actions", "nominal_policy", "run_filtered", "run_shield",
           "start_states"]
