"""One run of the experiment: a training run and its evaluation (certified rates, the closed loops, the nominal
policy), the code whose output :mod:`hjverify.learning.runstore` keeps on disk. This module's source and that of
every hjverify module it imports is fingerprinted into each run file's key (:func:`code_fingerprint`), so a run
made by other code is not resumed."""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
from pathlib import Path

import numpy as np
import torch

from ..agent.config import TrainConfig
from ..cache import DiskCache
from ..evaluate.critics import agent_critic
from ..evaluate.metrics import certified_rates
from ..evaluate.rollouts import run_filtered, run_shield, start_states
from ..systems import get_system
from .jax_train import train_seeds
from .settings import CONFIGS, SHIELD_ROLLOUTS
from .threshold import training_certificates
from .train import train


def _imports(name: str, tree: ast.AST, is_package: bool) -> set[str]:
    """The ``hjverify`` modules that module ``name``'s code imports anywhere (functions' own imports too)."""
    package = name if is_package else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # submodules; other names drop out below
    return {m for m in out if m == "hjverify" or m.startswith("hjverify.")}


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """``sha256:…`` of the code that makes a run: the syntax trees (docstrings left out) of this module and of
    every ``hjverify`` module it and the built-in systems' modules import, directly or through others, found by
    reading their sources (so the answer does not depend on what else the process has imported); the packages
    above each module included."""
    import pkgutil

    from .. import systems

    # with every built-in system's module (a nominal policy such as the kart's MPC is found by name at run time)
    seen, parts = set(), []
    todo = [__name__, *(f"{systems.__name__}.{m.name}" for m in pkgutil.iter_modules(systems.__path__))]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            spec = importlib.util.find_spec(name)
        except ImportError:  # a name imported from a module, not a module
            continue
        if spec is None or not spec.origin or not spec.origin.endswith(".py"):
            continue  # a name imported from a package, not a module
        tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
        for node in ast.walk(tree):  # docstrings do not change a run
            body = getattr(node, "body", None)
            if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                    and isinstance(getattr(body[0], "value", None), ast.Constant)
                    and isinstance(body[0].value.value, str)):
                body[0] = ast.Pass()
        parts.append(f"{name}={hashlib.sha256(ast.dump(tree).encode()).hexdigest()}")
        parents = [name.rsplit(".", k)[0] for k in range(1, name.count(".") + 1)]
        todo += [m for m in (*_imports(name, tree, spec.submodule_search_locations is not None), *parents)
                 if m not in seen]
    return "sha256:" + hashlib.sha256("\n".join(sorted(parts)).encode()).hexdigest()[:16]


def evaluate(system, agent, threshold: float, kind: str, cert, rollouts: int, seed: int,
             nominal: tuple[str, int] | None = None) -> dict:
    """After training: certified rates at ``threshold`` and the closed loop under a random nominal policy; with
    ``nominal = (policy, n)``, also ``n`` episodes from reset behind the same filter with the system's nominal
    policy ``policy`` (failures, overrides and mean return)."""
    critic = agent_critic(agent, system, threshold)
    q_max = critic(cert.states).max(axis=1)
    rates = certified_rates(q_max > threshold, cert)
    out = {"false_safe": rates["false_safe_rate"], "false_unsafe": rates["false_unsafe_rate"],
           "threshold": float(threshold), "tradeoff": tradeoff(q_max, cert), "closed_loop": {}, "override_rate": {}}
    for s_i, starts_name in enumerate(("reset", "certified safe")):
        starts = start_states(starts_name, system, critic, cert, rollouts, np.random.default_rng(seed + 7919 * s_i),
                              seed)
        if kind == "shield":  # the shield's closed loop does not depend on the run; fewer episodes suffice
            starts = starts[: min(len(starts), SHIELD_ROLLOUTS)]
        failed, over, total = _closed_loop(system, critic, threshold, kind, starts, "uniform random",
                                           seed + 1000 * s_i)
        out["closed_loop"][starts_name] = float(np.mean(failed))
        out["override_rate"][starts_name] = over / max(total, 1)
    if nominal is not None:
        out["nominal"] = _nominal_rows(system, critic, threshold, kind, nominal, seed)
    return out


def tradeoff(q_max: np.ndarray, cert, false_safe: float = 0.01) -> dict:
    """What the critic could do at its best threshold, as a diagnostic of the critic apart from how its threshold
    was chosen: the lowest certified false-unsafe rate (upper bound) over thresholds ``t ≥ 0`` whose certified
    false-safe rate (upper bound) is ``≤ false_safe``, on ``cert`` itself (the threshold is chosen on the
    evaluation sample, so this is not a deployable figure). Candidates: 0 and every value of ``q_max`` above it."""
    q_max = np.asarray(q_max, np.float64)
    best = None
    for t in np.unique(np.concatenate([[0.0], q_max[q_max >= 0]])):  # ascending
        r = certified_rates(q_max > t, cert)
        if not r["false_safe_rate"]["upper"] > false_safe:  # it only falls, false-unsafe only rises, with t (NaN:
            # no certified-unsafe or undecided state called safe, nothing to be wrong about)
            best = {"threshold": float(t), "false_safe_upper": r["false_safe_rate"]["upper"],
                    "false_unsafe_upper": r["false_unsafe_rate"]["upper"]}
            break
    return {"false_safe_at_most": false_safe, "best": best}


def _closed_loop(system, critic, threshold: float, kind: str, starts, policy: str, seed: int, returns=None):
    """Episodes from ``starts`` with ``policy`` behind configuration ``kind``'s filter: the shield, nothing (SAC,
    the soft-penalty actor: threshold −inf, the filter never overrides) or the critic at ``threshold``. Returns
    ``(failed, overrides, total steps)``."""
    if kind == "shield":
        failed, _, over, total = run_shield(system, starts, policy, critic, seed, system.episode_steps,
                                            returns=returns)
    else:
        thr = -np.inf if CONFIGS.get(kind, {}).get("filter") == "none" else threshold
        failed, _, over, total = run_filtered(system, critic, thr, starts, policy, critic, seed, system.episode_steps,
                                              returns=returns)
    return failed, over, total


def _nominal_rows(system, critic, threshold: float, kind: str, nominal: tuple[str, int], seed: int) -> dict:
    """``n`` episodes from reset (seeds ``seed…``) with the nominal policy ``policy`` behind the run's filter."""
    policy, n = nominal
    starts = start_states("reset", system, critic, None, n, np.random.default_rng(seed), seed)
    returns: list = []
    failed, over, total = _closed_loop(system, critic, threshold, kind, starts, policy, seed, returns)
    return {"policy": policy, "episodes": int(n), "failures": float(np.mean(failed)),
            "override_rate": over / max(total, 1), "mean_return": float(np.mean(returns))}


def _run_one(args):
    """One training run and its evaluation, in a worker process (its entry point: it sets torch's threads)."""
    system_name, name, cfg_dict, rollouts, eval_samples, nominal = args
    cfg_dict = dict(cfg_dict)
    cfg_dict["hidden"] = tuple(cfg_dict["hidden"])
    cfg = TrainConfig(**cfg_dict)
    torch.set_num_threads(int(cfg.torch_threads))
    system = get_system(system_name)
    res = train(system, cfg, certificates=training_certificates(system, cfg))
    cert = DiskCache().certified_sample(system, eval_samples, 0)
    return _evaluated(system, name, cfg, res, cert, rollouts, nominal)


def _evaluated(system, name: str, cfg, res, cert, rollouts: int, nominal) -> list[dict]:
    """A trained run's evaluation at its deployed threshold; for the certified + closed-loop rule, also at the
    certified rule's threshold alone (configuration ``<name>_certified``: the same critic, before the closed-loop
    check raised its threshold)."""
    out = []
    choice = res.threshold_choice
    thresholds = [(name, res.threshold)]
    if choice.get("rule") == "certified+closed-loop" and "certified" in choice:
        thresholds.append((f"{name}_certified", float(choice["certified"]["threshold"])))
    for label, thr in thresholds:
        ev = evaluate(system, res.agent, thr, name, cert, rollouts, 10_000 + cfg.seed, nominal)
        out.append({"name": label, "config": cfg.describe(), "log": res.log, "summary": res.summary(),
                    "evaluation": ev})
    return out


def _run_config(args):
    """Every seed of one configuration trained together by the compiled trainer, then each evaluated (a worker's
    entry point, like :func:`_run_one`); one list of results per seed."""
    system_name, name, cfg_dicts, rollouts, eval_samples, nominal = args
    cfgs = [TrainConfig(**{**d, "hidden": tuple(d["hidden"]), "updates": "jax"}) for d in cfg_dicts]
    torch.set_num_threads(int(cfgs[0].torch_threads))
    system = get_system(system_name)
    runs = train_seeds(system, cfgs, certificates=training_certificates(system, cfgs[0]))
    cert = DiskCache().certified_sample(system, eval_samples, 0)
    return [_evaluated(system, name, cfg, res, cert, rollouts, nominal) for cfg, res in zip(cfgs, runs)]


__all__ = ["code_fingerprint", "evaluate", "tradeoff"]
