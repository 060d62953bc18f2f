"""What a system provides to the solver, the environments, the plots, the benchmark and the audit.

A new system is one module with a :class:`System` subclass and one :func:`hjverify.systems.register` call;
everything else (solver, kernels, certification, artifacts, plots, bench, learning, audit) reads what it needs from
the class. What the system needs from elsewhere — its Gymnasium environment, a certification strategy of its own —
it names by ``"module:Name"`` references (:mod:`hjverify.entrypoints`), imported only when used.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import inspect
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


@dataclass(frozen=True)
class StateVar:
    """One state coordinate: name, unit and the default grid bounds.

    A ``periodic`` coordinate (an angle) lives on the circle ``[low, high)``: ``low`` and ``high`` are the same
    point, grids place ``nodes`` nodes at ``low + i·(high − low)/nodes`` (``high`` itself is not a node) and
    interpolate across the seam, and no successor ever leaves the box along it. The system's ``step`` need not
    wrap the coordinate (the environment may not either); everything that reads a grid wraps it.
    """

    name: str  #: identifier, also the observation order
    unit: str  #: physical unit, "" for dimensionless
    low: float  #: default grid lower bound
    high: float  #: default grid upper bound (for a periodic coordinate: low + the period)
    nodes: int  #: default node count along this axis
    periodic: bool = False  #: the coordinate is an angle with period ``high − low``


@dataclass(frozen=True)
class PlotSpec:
    """How to picture a value on this system: the two plotted axes and the values at which the others are cut."""

    axes: tuple[int, int]  #: state indices on the horizontal and vertical axes
    cuts: dict[int, tuple[float, ...]] = field(default_factory=dict)  #: other axis -> values to cut at


class System(ABC):
    """A discrete-time, discrete-action system with a safety margin.

    Subclasses set the class attributes and implement :attr:`actions`, :meth:`step` and :meth:`margin`.
    ``step`` and ``margin`` are written once against an array namespace ``xp`` (``numpy`` or ``jax.numpy``),
    take states of shape ``[..., d]`` in the order of :attr:`state_vars`, and are elementwise in the leading
    dimensions, so they can be vectorised, jitted and vmapped.
    """

    name: ClassVar[str]  #: registry name, also used in file names
    action_labels: ClassVar[tuple[str, ...]]  #: one human-readable label per action index
    #: Gymnasium environment id of this system, or None if it has no environment (cannot be trained on).
    env_id: ClassVar[str | None] = None
    #: ``"module:Class"`` of an environment hjverify registers under :attr:`env_id` (None: the id is Gymnasium's
    #: own or another package's)
    env_entry_point: ClassVar[str | None] = None
    #: steps in an episode of the environment (its time limit); None without an environment.
    episode_steps: ClassVar[int | None] = None
    #: horizon of the undiscounted truth the audit compares with: the H-step value where the undiscounted
    #: interpolating iteration does not converge; None to iterate to convergence.
    undiscounted_horizon: ClassVar[int | None] = None
    preferred_kernel: ClassVar[str] = "fused"  #: the sweep kernel ``kernel="auto"`` picks for this system
    plot: ClassVar[PlotSpec]  #: how solutions of this system are pictured
    #: the slice on which an audit pictures a critic against certified verdicts: (axes, {other axis: value})
    verdict_slice: ClassVar[tuple[tuple[int, int], dict[int, float]]] = ((0, 1), {})
    bench_grids: ClassVar[tuple[tuple[int, ...], ...]] = ()  #: grid shapes timed by ``hjverify bench``
    #: nominal policies of the system's own, by name: ``"module:Class"`` built as ``Class(system)`` and called as
    #: ``policy(obs [B, d]) -> action indices [B]`` (the closed loop's ``--nominal NAME``; e.g. the kart's MPC)
    nominal_policies: ClassVar[dict[str, str]] = {}
    #: ``"module:Class"`` of the system's own :class:`~hjverify.certify.strategy.Strategy` subclass; None: the
    #: generic strategy (viability kernels, a grid-value heuristic, beam search, interval enumeration)
    certifier: ClassVar[str | None] = None
    #: cells per axis of the sound viability kernels the generic strategy uses (None: no viability kernel)
    viability_cells: ClassVar[tuple[int, ...] | None] = None
    #: ``"module:Class"`` of the :class:`~hjverify.systems.env.EnvLink` that connects this system to its
    #: environment (None: the default link — ``env.unwrapped.state``, action index = environment action)
    env_link: ClassVar[str | None] = None
    #: a version the author bumps when the dynamics change; None: the fingerprint is a hash of the code of the
    #: module that defines the class (see :meth:`fingerprint`)
    version: ClassVar[str | None] = None

    params: Any  #: frozen dataclass of physical parameters
    state_vars: tuple[StateVar, ...]  #: the state coordinates (set by ``__init__``, may depend on params)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.state_vars)

    @property
    def state_units(self) -> tuple[str, ...]:
        return tuple(v.unit for v in self.state_vars)

    @property
    def state_dim(self) -> int:
        return len(self.state_vars)

    @property
    def periodic(self) -> tuple[bool, ...]:
        """Per state coordinate: periodic (an angle)."""
        return tuple(v.periodic for v in self.state_vars)

    @classmethod
    def reference(cls) -> str:
        """``"module:Class"``: where the class is imported from (recorded in every artifact)."""
        return f"{cls.__module__}:{cls.__qualname__}"

    @classmethod
    def fingerprint(cls) -> str | None:
        """What identifies the system's code in artifacts, so a cached result of other code is never reused:
        ``version:<v>`` where the class declares :attr:`version`, else the sha256 of the code (its syntax tree,
        docstrings and comments left out) of the module that defines the class. None where the source cannot
        be read (a class typed into an interactive session: declare a ``version``)."""
        if cls.version is not None:
            return f"version:{cls.version}"
        return _module_fingerprint(cls.__module__)

    @property
    def n_actions(self) -> int:
        return len(self.action_labels)

    @property
    @abstractmethod
    def actions(self) -> np.ndarray:
        """Action values, shape ``[n_actions, action_dim]``; row ``i`` is what action index ``i`` applies."""

    @abstractmethod
    def step(self, state, action: int, xp=np):
        """Successor of ``state`` (shape ``[..., d]``) under action index ``action``."""

    def step_exact(self, state: np.ndarray, action: int) -> np.ndarray:
        """One step of a single state ``[d]`` in exactly the environment's float64 arithmetic (what the shield and
        the witness replays simulate). The default is :meth:`step` on the 1-D array, which is what ``Kart-v0``
        calls; a system whose environment computes differently overrides it."""
        return self.step(np.asarray(state, dtype=np.float64), action, xp=np)

    @abstractmethod
    def margin(self, state, xp=np):
        """Safety margin ``g`` (``< 0`` is failure), shape ``state.shape[:-1]``."""

    def constraint_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)``: a box that contains every state with ``g ≥ 0`` (±inf where unconstrained). Certificates
        intersect enclosures with it, since states outside it have failed. The default constrains nothing."""
        return np.full(self.state_dim, -np.inf), np.full(self.state_dim, np.inf)

    def sample_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the box that ``certify --samples`` and ``validate`` draw states from: by default the
        domain (the default grid box)."""
        low, high, _ = self.default_domain()
        return np.array(low), np.array(high)

    def default_domain(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
        """``(low, high, nodes)`` of the default grid."""
        return (
            tuple(v.low for v in self.state_vars),
            tuple(v.high for v in self.state_vars),
            tuple(v.nodes for v in self.state_vars),
        )

    def describe(self) -> dict:
        """JSON-ready description stored in artifacts: the name, where the class lives and the fingerprint of its
        code, the parameters, the state layout and the actions. Two systems are the same problem iff their
        descriptions are equal."""
        out = {
            "name": self.name,
            "reference": self.reference(),
            "fingerprint": self.fingerprint(),
            "params": dataclasses.asdict(self.params),
            "state_names": list(self.state_names),
            "state_units": list(self.state_units),
            "actions": np.asarray(self.actions).tolist(),
            "action_labels": list(self.action_labels),
        }
        if any(self.periodic):
            out["periodic"] = list(self.periodic)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"


@functools.cache
def _module_fingerprint(module_name: str) -> str | None:
    module = sys.modules.get(module_name)
    try:
        source = inspect.getsource(module)
    except (OSError, TypeError):
        return None
    tree = ast.parse(source)
    for node in ast.walk(tree):  # docstrings do not change the dynamics
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(
                getattr(body[0], "value", None), ast.Constant) and isinstance(body[0].value.value, str):
            body[0] = ast.Pass()
    return "sha256:" + hashlib.sha256(ast.dump(tree).encode()).hexdigest()[:16]


def difference(a: System, b: System) -> str:
    """How two systems differ, in words for an error message: their names, else the parameters that differ
    (``tau 0.05 against 0.01``), else what else does (their code, state layout or actions)."""
    da, db = a.describe(), b.describe()
    if da["name"] != db["name"]:
        return f"system {da['name']!r} against {db['name']!r}"
    params = [f"{k} {da['params'].get(k)!r} against {db['params'].get(k)!r}"
              for k in sorted(set(da["params"]) | set(db["params"])) if da["params"].get(k) != db["params"].get(k)]
    if params:
        return f"{da['name']} with other parameters: " + ", ".join(params)
    other = [k for k in da if da[k] != db.get(k)]
    return f"{da['name']} with another {', '.join(other) or 'description'}"
