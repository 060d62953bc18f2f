"""Systems by name: the registry every command and artifact reader looks systems up in.

A system is reached by

* its registered name — ``register(MySystem)`` (the name is ``MySystem.name``), or ``register("name",
  "module:Class")`` to import the module only when the system is first used;
* an entry point of an installed package, group ``hjverify.systems`` (``name = "module:Class"``), read on the
  first lookup and imported on first use;
* a ``"module:Class"`` reference wherever a system name is accepted (``hjverify solve mypkg.dubins:Dubins``),
  imported from the current folder or the environment and registered under the class's name.
"""

from __future__ import annotations

import math

from ..entrypoints import is_reference, load
from ..errors import InputError
from .base import System

ENTRY_POINT_GROUP = "hjverify.systems"

_REGISTRY: dict[str, type[System] | str] = {}  #: name -> class, or a "module:Class" not imported yet
_entry_points_read = False


def register(system, reference: str | None = None) -> None:
    """Make a system available as ``get_system(name)`` and on the command line.

    ``register(MySystem)`` registers the class under ``MySystem.name``; ``register("name", "module:Class")`` records
    the reference and imports it on first use. Registering a name again replaces the earlier entry.
    """
    if isinstance(system, str):
        if reference is None or not is_reference(reference):
            raise InputError(f"register({system!r}, ...) needs a 'module:Class' reference", param="system")
        _REGISTRY[system] = reference
        return
    if not (isinstance(system, type) and issubclass(system, System)):
        raise InputError(f"register() takes a System subclass (or a name and a 'module:Class'), got {system!r}",
                         param="system")
    name = getattr(system, "name", None)
    if not isinstance(name, str) or not name:
        raise InputError(f"{system.__qualname__} has no class attribute 'name'; give it one (e.g. name = 'dubins')",
                         param="system")
    _REGISTRY[name] = system
    register_env(system)  # gym.make(env_id) works from here on


def register_env(cls) -> None:
    """Register ``cls``'s own Gymnasium environment (``env_entry_point`` under ``env_id``, with the episode
    length) unless Gymnasium has that id already; nothing of the environment is imported until it is made."""
    if cls.env_id is not None and cls.env_entry_point is not None:
        import gymnasium as gym

        if cls.env_id not in gym.registry:
            gym.register(id=cls.env_id, entry_point=cls.env_entry_point, max_episode_steps=cls.episode_steps)


def _read_entry_points() -> None:
    global _entry_points_read
    if _entry_points_read:
        return
    _entry_points_read = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        _REGISTRY.setdefault(ep.name, ep.value)


def available() -> list[str]:
    """Names of the registered systems (installed entry points included)."""
    _read_entry_points()
    return sorted(_REGISTRY)


def system_class(name: str) -> type[System]:
    """The class registered under ``name``, or that a ``"module:Class"`` reference names (then registered)."""
    if is_reference(name):
        cls = load(name, "system", param="system")
        if not (isinstance(cls, type) and issubclass(cls, System)):
            raise InputError(f"system {name!r} is not a hjverify.systems.System subclass", param="system")
        register(cls)
        return cls
    _read_entry_points()
    if name not in _REGISTRY:
        raise InputError(f"unknown system {name!r}; choose one of: {', '.join(available())}, or give "
                         "'module:Class' of your own System subclass", param="system")
    entry = _REGISTRY[name]
    if isinstance(entry, str):
        cls = load(entry, f"system {name!r}", param="system")
        if not (isinstance(cls, type) and issubclass(cls, System)):
            raise InputError(f"system {name!r} ({entry}) is not a hjverify.systems.System subclass", param="system")
        _REGISTRY[name] = entry = cls
    return entry


def loaded_classes() -> list[type[System]]:
    """The registered classes already imported (references not yet used are left alone)."""
    return [entry for entry in _REGISTRY.values() if isinstance(entry, type)]


def trainable() -> list[str]:
    """Systems with a Gymnasium environment (``System.env_id``): the ones ``train`` and the closed loop accept."""
    return [name for name in available() if system_class(name).env_id is not None]


def get_system(name: str, params: dict | None = None) -> System:
    """An instance of a registered system (a name or a ``"module:Class"``), with ``params`` (a dict of parameter
    overrides) if given."""
    factory = system_class(name)
    if not params:
        return factory()
    defaults = factory().params
    cls = type(defaults)
    if not isinstance(params, dict):
        raise InputError(f"parameters for system {name!r} must be a mapping, got {type(params).__name__}",
                         param="params")
    params = {k: tuple(v) if isinstance(getattr(defaults, k, None), tuple) and isinstance(v, list) else v
              for k, v in params.items()}
    for key, value in params.items():
        _check_parameter(name, key, value, getattr(defaults, key, None))
    try:
        return factory(cls(**params))
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad parameters for system {name!r}: {exc}", param="params") from None


def _check_parameter(name: str, key: str, value, default) -> None:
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


__all__ = ["ENTRY_POINT_GROUP", "available", "get_system", "loaded_classes", "register", "register_env",
           "system_class", "trainable"]
