"""Systems: what is solved, certified and learned. ``get_system("cartpole")`` returns a fresh instance.

The contract every system fulfils is :class:`System` (``base``); the registry (``registry``) finds systems by name,
by installed entry point or by ``"module:Class"``; ``env`` links a system to its Gymnasium environment. A new
system is one module with a :class:`System` subclass plus one :func:`register` call (here, in a user's own file, or
as an entry point of the user's package).
"""

from __future__ import annotations

from .base import PlotSpec, StateVar, System, difference
from .cartpole import CartPole, CartPoleParams
from .double_integrator import DoubleIntegrator, DoubleIntegratorParams
from .kart import Kart, KartParams, kart_rk4
from .pendulum import Pendulum, PendulumParams
from .registry import available, get_system, register, system_class, trainable

register(CartPole)
register(DoubleIntegrator)
register(Kart)
register(Pendulum)

__all__ = [
    "CartPole",
    "CartPoleParams",
    "DoubleIntegrator",
    "DoubleIntegratorParams",
    "Kart",
    "KartParams",
    "Pendulum",
    "PendulumParams",
    "PlotSpec",
    "StateVar",
    "System",
    "available",
    "difference",
    "get_system",
    "kart_rk4",
    "register",
    "system_class",
    "trainable",
]
