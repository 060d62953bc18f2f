"""What a system provides to the solver, the environments and the audit."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np


@dataclass(frozen=True)
class StateVar:
    """One state coordinate: name, unit and the default grid bounds."""

    name: str  #: identifier, also the observation order
    unit: str  #: physical unit, "" for dimensionless
    low: float  #: default grid lower bound
    high: float  #: default grid upper bound
    nodes: int  #: default node count along this axis


class System:
    """A discrete-time, discrete-action system with a safety margin.

    Subclasses set the class attributes and implement :meth:`step` and :meth:`margin`. Both are written once
    against an array namespace ``xp`` (``numpy`` or ``jax.numpy``), take states of shape ``[..., d]`` in the
    order of :attr:`state_vars`, and are elementwise in the leading dimensions, so they can be vectorised,
    jitted and vmapped.
    """

    name: ClassVar[str]
    state_vars: ClassVar[tuple[StateVar, ...]]
    action_labels: ClassVar[tuple[str, ...]]
    params: Any  # frozen dataclass of physical parameters
    #: steps of the environment's episode (its time limit); the audit's undiscounted truth is the value over
    #: this horizon where the undiscounted iteration does not converge. None: iterate to convergence.
    horizon: ClassVar[int | None] = None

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
    def n_actions(self) -> int:
        return len(self.action_labels)

    @property
    def actions(self) -> np.ndarray:
        """Action values, shape ``[n_actions, action_dim]``; row ``i`` is what action index ``i`` applies."""
        raise NotImplementedError

    def default_domain(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
        """``(low, high, nodes)`` of the default grid."""
        return (
            tuple(v.low for v in self.state_vars),
            tuple(v.high for v in self.state_vars),
            tuple(v.nodes for v in self.state_vars),
        )

    def step(self, state, action: int, xp=np):
        """Successor of ``state`` (shape ``[..., d]``) under action index ``action``."""
        raise NotImplementedError

    def margin(self, state, xp=np):
        """Safety margin ``g`` (``< 0`` is failure), shape ``state.shape[:-1]``."""
        raise NotImplementedError

    def describe(self) -> dict:
        """JSON-ready description stored in artifacts."""
        return {
            "name": self.name,
            "params": dataclasses.asdict(self.params),
            "state_names": list(self.state_names),
            "state_units": list(self.state_units),
            "actions": np.asarray(self.actions).tolist(),
            "action_labels": list(self.action_labels),
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"
