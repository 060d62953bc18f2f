"""Systems by name. ``get_system("cartpole")`` returns a fresh instance with default parameters."""

from __future__ import annotations

import math
from collections.abc import Callable

from ..errors import InputError
from .base import PlotSpec, StateVar, System
from .cartpole import CartPole, CartPoleParams
from .double_integrator import DoubleIntegrator, DoubleIntegratorParams
from .kart import Kart, KartParams, kart_rk4

_REGISTRY: dict[str, Callable[..., System]] = {}


def register(name: str, factory: Callable[..., System]) -> None:
    """Make ``factory`` available as ``get_system(name)`` and ``hjverify solve name``."""
    _REGISTRY[name] = factory


def available() -> list[str]:
    return sorted(_REGISTRY)


def trainable() -> list[str]:
    """Systems with a Gymnasium environment (``System.env_id``): the ones ``train`` and the closed loop accept."""
    return [name for name in available() if _REGISTRY[name]().env_id is not None]


def get_system(name: str, params: dict | None = None) -> System:
    """Instantiate a registered system; ``params`` (a dict of parameter overrides) is optional."""
    if name not in _REGISTRY:
        raise InputError(f"unknown system {name!r}; choose one of: {', '.join(available())}", param="system")
    factory = _REGISTRY[name]
    if not params:
        return factory()
    defaults = factory().params
    cls = type(defaults)
    if not isinstance(params, dict):
        raise InputError(f"parameters for system {name!r} must be a mapping, got {type(params).__name__}",
                         param="params")
    for key, value in params.items():
        default = getattr(defaults, key, None)
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
                raise InputError(f"parameter {key!r} of system {name!r} must be a finite number, got {value!r}",
                                 param="params")
            if abs(value) > 1e6 or (default > 0 and value <= 0):
                raise InputError(f"parameter {key!r} of system {name!r} is {value!r}; it must be "
                                 f"{'positive and ' if default > 0 else ''}at most 1e6 in magnitude", param="params")
        elif default is not None and type(value) is not type(default):
            raise InputError(f"parameter {key!r} of system {name!r} must be a {type(default).__name__}, got "
                             f"{value!r}", param="params")
    try:
        return factory(cls(**params))
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad parameters for system {name!r}: {exc}", param="params") from None


register("cartpole", CartPole)
register("double-integrator", DoubleIntegrator)
register("kart", Kart)

__all__ = [
    "CartPole",
    "CartPoleParams",
    "DoubleIntegrator",
    "DoubleIntegratorParams",
    "Kart",
    "KartParams",
    "PlotSpec",
    "StateVar",
    "System",
    "available",
    "get_system",
    "kart_rk4",
    "register",
    "trainable",
]
