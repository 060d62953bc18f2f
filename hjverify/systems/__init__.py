"""Systems by name. ``get_system("cartpole")`` returns a fresh instance with default parameters."""

from __future__ import annotations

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
    cls = type(factory().params)
    try:
        return factory(cls(**params))
    except TypeError as exc:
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
