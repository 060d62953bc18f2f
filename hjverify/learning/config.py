"""Training configuration: one frozen dataclass that owns every default, help text and check."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from ..errors import InputError


def _option(default, help: str, **meta):
    """A configuration field whose default, help text and (optional) choices live in one place."""
    return field(default=default, metadata={"help": help, **meta})


@dataclass(frozen=True)
class TrainConfig:
    episodes: int = _option(100, "training episodes")
    seed: int = _option(0, "seeds the environment, torch and numpy")
    filter: str = _option("lrsf", "lrsf (least-restrictive safety filter) or none (plain SAC baseline)",
                          choices=("lrsf", "none"))
    gamma: float = _option(0.99, "discount of the task reward, in (0, 1)")
    gamma_safety: float = _option(0.99, "discount of the safety Bellman target, in (0, 1)")
    threshold: float = _option(0.0, "the filter keeps the policy's action while Q_safe(s, a) > threshold")
    hidden: tuple[int, ...] = _option((64, 64), "hidden layer widths of every network")
    lr: float = _option(3e-4, "Adam learning rate (policy, critics, temperature)")
    safety_lr: float = _option(1e-3, "Adam learning rate of the safety critics")
    batch_size: int = _option(256, "minibatch size")
    buffer_size: int = _option(100_000, "replay capacity (transitions)")
    learning_starts: int = _option(64, "environment steps of uniform random nominal actions before updates begin")
    tau: float = _option(0.005, "Polyak averaging rate of all target networks")
    target_entropy_scale: float = _option(0.75, "target entropy = scale * log(n_actions); < 0.98 for few actions")
    updates_per_step: int = _option(1, "gradient updates per environment step")
    safety_updates_per_step: int = _option(4, "safety-critic updates per environment step (it must learn fast "
                                           "to matter early)")
    max_episode_steps: int | None = _option(None, "override the environment's time limit")
    torch_threads: int = _option(1, "torch intra-op threads the entry points set (small networks are fastest "
                                 "on one)")

    def __post_init__(self):
        def bad(name, why):
            raise InputError(f"{name} {why}, got {getattr(self, name)!r}", param=name)

        if self.filter not in ("lrsf", "none"):
            bad("filter", "must be 'lrsf' or 'none'")
        for name in ("gamma", "gamma_safety"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 < v < 1.0):
                bad(name, "must be in (0, 1)")
        if not (isinstance(self.threshold, (int, float)) and math.isfinite(self.threshold)):
            bad("threshold", "must be a finite number")
        for name in ("episodes", "seed", "batch_size", "buffer_size", "learning_starts", "updates_per_step",
                     "safety_updates_per_step", "torch_threads"):
            if not isinstance(getattr(self, name), int) or isinstance(getattr(self, name), bool):
                bad(name, "must be an integer")
        if not 0 <= self.seed <= 2**32 - 1:
            bad("seed", "must be in [0, 2**32 - 1]")
        for name in ("episodes", "batch_size", "buffer_size", "torch_threads"):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        for name in ("learning_starts", "updates_per_step", "safety_updates_per_step"):
            if getattr(self, name) < 0:
                bad(name, "must be >= 0")
        for name in ("lr", "safety_lr", "tau", "target_entropy_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be a finite positive number")
        if self.tau > 1:
            bad("tau", "must be in (0, 1]")
        if self.max_episode_steps is not None and not (isinstance(self.max_episode_steps, int)
                                                       and self.max_episode_steps >= 1):
            bad("max_episode_steps", "must be a positive integer")
        hidden = tuple(self.hidden) if isinstance(self.hidden, (tuple, list)) else ()
        if not 1 <= len(hidden) <= 8 or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096
                                                for h in hidden):
            bad("hidden", "must be 1 to 8 layer widths in [1, 4096]")
        object.__setattr__(self, "hidden", hidden)

    def describe(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d
