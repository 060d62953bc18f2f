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

import dataclasses
import math

import numpy as np

from ..entrypoints import is_reference, load
from ..errors import InputError
from .base import System

ENTRY_POINT_GROUP = "hjverify.systems"

_REGISTRY: dict[str, type[System] | str] = {}  #: name -> class, or a "module:Class" not imported yet
_entry_points_read = False


def register(system, reference: str | None = None) -> None:
    """Make a system available as ``get_system(name)`` and on the command line.

    ``register(MySystem)`` registers the class under ``MySystem.name``; ``register("name", "module:Class")`` records
    the reference and imports it on first use. Registering a name again replaces the earlier entry, except a
    built-in system's name, which another class cannot take (an InputError).
    """
    if isinstance(system, str):
        if reference is None or not is_reference(reference):
            raise InputError(f"register({system!r}, ...) needs a 'module:Class' reference", param="system")
        _check_not_built_in(system, reference)
        _REGISTRY[system] = reference
        return
    if not (isinstance(system, type) and issubclass(system, System)):
        raise InputError(f"register() takes a System subclass (or a name and a 'module:Class'), got {system!r}",
                         param="system")
    name = getattr(system, "name", None)
    if not isinstance(name, str) or not name:
        raise InputError(f"{system.__qualname__} has no class attribute 'name'; give it one (e.g. name = 'dubins')",
                         param="system")
    _check_not_built_in(name, system)
    _REGISTRY[name] = system
    register_env(system)  # gym.make(env_id) works from here on


def _check_not_built_in(name: str, new) -> None:
    """A built-in system's name is not given to another class (its artifacts and caches are named by it)."""
    prev = _REGISTRY.get(name)
    if isinstance(prev, type) and prev.__module__.startswith(f"{__package__}.") and prev is not new:
        raise InputError(f"the system name {name!r} is hjverify's built-in {prev.__qualname__}; give your "
                         f"system another name (its class attribute name = ...)", param="system")


def _file_hint(name: str) -> str:
    """For a system named by its file: the 'module:Class' form that names it."""
    module = name.split(":", 1)[0]
    if module.endswith(".py") or "/" in module or "\\" in module:
        stem = module.replace("\\", "/").rsplit("/", 1)[-1].removesuffix(".py")
        return (f" (a file is named as 'module:Class' without .py or folders: '{stem}:YourClass', run from the "
                "file's folder or with it on PYTHONPATH)")
    return ""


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
        if _file_hint(name):
            raise InputError(f"system {name!r} is not a 'module:Class' reference{_file_hint(name)}", param="system")
        cls = load(name, "system", param="system")
        if not (isinstance(cls, type) and issubclass(cls, System)):
            raise InputError(f"system {name!r} is not a hjverify.systems.System subclass", param="system")
        register(cls)
        return cls
    _read_entry_points()
    if name not in _REGISTRY:
        raise InputError(f"unknown system {name!r}; choose one of: {', '.join(available())}, or give "
                         f"'module:Class' of your own System subclass{_file_hint(name)}", param="system")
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
        return check_contract(_construct(factory, name), name)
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
        system = factory(cls(**params))
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad parameters for system {name!r}: {exc}", param="params") from None
    return check_contract(system, name)


CONTRACT = "docs/architecture.md, 'How to add a system'"  #: where the System contract is written down


def _construct(factory, name: str) -> System:
    try:
        return factory()
    except TypeError as exc:  # an abstract method left out, or an __init__ that needs arguments
        raise InputError(f"system {name!r} cannot be made: {exc} (the contract: {CONTRACT})", param="system") from None


def _contract_error(name: str, what: str) -> InputError:
    return InputError(f"system {name!r} breaks the System contract: {what} (see {CONTRACT})", param="system")


def _evaluate(system, states: np.ndarray, n_actions: int):
    """``(margin, [(successors, whether step wrote into its input)] per action)`` on ``states``."""
    import warnings

    with warnings.catch_warnings(), np.errstate(all="ignore"):  # a NaN is reported below, not warned about
        warnings.simplefilter("ignore", RuntimeWarning)
        g = np.asarray(system.margin(states.copy(), xp=np), dtype=np.float64)
        steps = []
        for a in range(n_actions):
            given = states.copy()
            steps.append((np.asarray(system.step(given, a, xp=np), dtype=np.float64),
                          not np.array_equal(given, states)))
    return g, steps


def check_contract(system: System, name: str | None = None, n: int = 64) -> System:
    """``system`` if it keeps the parts of the System contract a few evaluations can check, else an InputError
    naming the part broken: one label per row of ``actions`` (``[n_actions, action_dim]``), the parameters a
    frozen dataclass; on ``n`` states drawn in the sample box (seed 0), ``margin(states, xp=np)`` of shape
    ``[n]``, finite, and ``step(states, a, xp=np)`` for every action of shape ``[n, d]``, finite from the states
    inside the constraints, without writing into ``states``. A system that breaks them would give wrong answers
    quietly (an action left out of the search, a witness through NaN) or a traceback much later."""
    name = name or getattr(system, "name", type(system).__name__)
    params = getattr(system, "params", None)
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        raise _contract_error(name, "params must be an instance of a frozen dataclass (@dataclass(frozen=True))")
    if not type(params).__dataclass_params__.frozen:
        raise _contract_error(name, f"params ({type(params).__name__}) must be a frozen dataclass: declare it "
                                    "@dataclass(frozen=True) (solutions and certificates are keyed by the "
                                    "parameters, which must not change under them)")
    key = (type(system), repr(system.params), n)
    if key not in _CHECKED:  # once per class and parameters: the same evaluations give the same answer
        _check_evaluations(system, name, n)
        _CHECKED.add(key)
    return system


_CHECKED: set = set()  #: (class, parameters, n) whose contract check passed


def _check_evaluations(system: System, name: str, n: int) -> None:
    try:
        labels, actions = tuple(system.action_labels), np.asarray(system.actions, dtype=np.float64)
        d, (low, high) = system.state_dim, system.sample_box()
    except (AttributeError, TypeError, ValueError) as exc:
        raise _contract_error(name, f"{type(exc).__name__}: {exc}") from None
    if not labels or actions.ndim != 2 or actions.shape[0] != len(labels):
        raise _contract_error(name, f"actions has shape {list(actions.shape)} for {len(labels)} action_labels; "
                                    "it must be [n_actions, action_dim] with one label per row")
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if low.shape != (d,) or high.shape != (d,) or not (np.isfinite(low).all() and np.isfinite(high).all()
                                                       and np.all(high >= low)):
        raise _contract_error(name, f"the sample box is {low.tolist()} to {high.tolist()}; each state variable "
                                    "needs finite bounds with low <= high")
    states = np.random.default_rng(0).uniform(low, high, size=(n, d))
    try:
        g, steps = _evaluate(system, states, len(labels))
    except InputError:
        raise
    except (TypeError, ValueError, AttributeError, IndexError, ArithmeticError) as exc:
        raise _contract_error(name, f"step(states, action, xp=np) or margin(states, xp=np) on [{n}, {d}] "
                                    f"states raised {type(exc).__name__}: {exc}") from None
    if g.shape != (n,):
        raise _contract_error(name, f"margin of {n} states has shape {list(g.shape)}, not [{n}]")
    for a, (nxt, wrote) in enumerate(steps):
        if nxt.shape != (n, d):
            raise _contract_error(name, f"step of {n} states under action {a} has shape {list(nxt.shape)}, "
                                        f"not [{n}, {d}]")
        if wrote:
            raise _contract_error(name, "step writes into the states it is given; return a new array")
        bad = ~np.isfinite(nxt).all(axis=1) & (g >= 0)
        if bad.any():
            raise _contract_error(name, f"step gives non-finite values from state {states[bad][0].tolist()} "
                                        f"(inside the constraints) under action {a}")
    if not np.isfinite(g).all():
        raise _contract_error(name, f"margin is not finite at state {states[~np.isfinite(g)][0].tolist()}")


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


__all__ = ["ENTRY_POINT_GROUP", "available", "check_contract", "get_system", "loaded_classes", "register", "register_env",
           "system_class", "trainable"]
