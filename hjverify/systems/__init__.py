"""Systems by name. ``get_system("cartpole")`` returns a fresh instance with default parameters."""

from __future__ import annotations

from collections.abc import Callable

from .base import StateVar, System
from .cartpole import CartPole, CartPoleParams
from .double_integrator import DoubleIntegrator, DoubleIntegratorParams
from .kart import Kart, KartParams, kart_rk4

_REGISTRY: dict[str, Callable[..., System]] = {}


def register(name: str, factory: Callable[..., System]) -> None:
    """Make ``factory`` available as ``get_system(name)`` and ``hjverify solve name``."""
    _REGISTRY[name] = factory


def available() -> list[str]:
    return sorted(_REGISTRY)


def get_system(name: str, params: dict | None = None) -> System:
    """Instantiate a registered system; ``params`` (a dict of parameter overrides) is optional."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown system {name!r}; choose one of: {', '.join(available())}")
    factory = _REGISTRY[name]
    if not params:
        return factory()
    proto = factory()
    cls = type(proto.params)
    try:
        return factory(cls(**params))
    except TypeError as exc:
        raise ValueError(f"bad parameters for system {name!r}: {exc}") from None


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
    "StateVar",
    "System",
    "available",
    "get_system",
    "kart_rk4",
    "register",
]
