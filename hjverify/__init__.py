"""hjverify: Hamilton-Jacobi reachability ground truth and verification of learned safety critics.

Public surface (each name is imported from its module on first use, so ``import hjverify`` stays cheap)::

    from hjverify import get_system, register, Grid, solve, SolverSettings, load_solution, save_solution
    from hjverify import certify_states, FOREVER, EPISODE, SafetyShield, SafetyFilter, load_critic, run_audit

The stages, one folder each: ``systems`` (what is solved), ``solving`` (grid value iteration), ``certify`` (proven
verdicts), ``io`` (file formats), ``cache`` (reuse), ``evaluate`` (critics, shield, closed loop, audit), ``agent``
and ``learning`` (the learned filter). See ``docs/architecture.md``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> the module that defines it
_PUBLIC = {
    "ArtifactError": "hjverify.errors", "CheckpointError": "hjverify.errors", "CriticError": "hjverify.errors",
    "HjverifyError": "hjverify.errors", "InputError": "hjverify.errors", "ResourceError": "hjverify.errors",
    "EPISODE": "hjverify.horizon", "FOREVER": "hjverify.horizon",
    "System": "hjverify.systems", "StateVar": "hjverify.systems", "PlotSpec": "hjverify.systems",
    "available_systems": "hjverify.systems", "get_system": "hjverify.systems", "register": "hjverify.systems",
    "Grid": "hjverify.solving", "Solution": "hjverify.solving", "SolverSettings": "hjverify.solving",
    "solve": "hjverify.solving",
    "Certificate": "hjverify.certify", "CertifySettings": "hjverify.certify", "certify_states": "hjverify.certify",
    "validate": "hjverify.certify",
    "load_solution": "hjverify.io", "save_solution": "hjverify.io", "load_certificate": "hjverify.io",
    "save_certificate": "hjverify.io", "DiskCache": "hjverify.cache",
    "SafetyShield": "hjverify.evaluate.shield", "SafetyFilter": "hjverify.evaluate.safety_filter",
    "load_critic": "hjverify.evaluate.critics", "run_audit": "hjverify.evaluate.audit",
    "AuditSettings": "hjverify.evaluate.audit",
}
_ALIASES = {"available_systems": "available"}
#: the stages, importable as attributes too (``hjverify.certify`` is always the subpackage)
_SUBPACKAGES = ("agent", "bench", "cache", "certify", "evaluate", "horizon", "io", "learning", "solving", "systems")


def __getattr__(name):
    if name in _SUBPACKAGES:
        return importlib.import_module(f"hjverify.{name}")
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), _ALIASES.get(name, name))
        globals()[name] = value
        return value
    raise AttributeError(f"module 'hjverify' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_PUBLIC])


def _register_environments() -> None:
    """``gym.make("hjverify/Kart-v0")`` works once hjverify is imported."""
    from .systems.env import register_envs

    register_envs()


_register_environments()

__all__ = sorted(_PUBLIC)
