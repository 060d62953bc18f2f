"""Training configuration: one frozen dataclass, every field documented."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class TrainConfig:
    episodes: int = 100  #: training episodes
    seed: int = 0  #: seeds the environment, torch and numpy
    filter: str = "lrsf"  #: "lrsf" (least-restrictive safety filter) or "none" (plain SAC baseline)
    gamma: float = 0.99  #: discount of the task reward
    gamma_safety: float = 0.99  #: discount of the safety Bellman target
    threshold: float = 0.0  #: the filter keeps the policy's action while Q_safe(s, a) > threshold
    hidden: tuple[int, ...] = (64, 64)  #: hidden layer widths of every network
    lr: float = 3e-4  #: Adam learning rate (policy, critics, temperature)
    safety_lr: float = 1e-3  #: Adam learning rate of the safety critics
    batch_size: int = 256  #: minibatch size
    buffer_size: int = 100_000  #: replay capacity (transitions)
    learning_starts: int = 64  #: environment steps of uniform random nominal actions before updates begin
    tau: float = 0.005  #: Polyak averaging rate of all target networks
    target_entropy_scale: float = 0.75  #: target entropy = scale * log(n_actions); < 0.98 for few actions
    updates_per_step: int = 1  #: gradient updates per environment step
    safety_updates_per_step: int = 4  #: safety-critic updates per environment step (it must learn fast to matter early)
    max_episode_steps: int | None = None  #: override the environment's time limit
    torch_threads: int = 1  #: torch intra-op threads (small networks are fastest on one)

    def __post_init__(self):
        if self.filter not in ("lrsf", "none"):
            raise ValueError(f"filter must be 'lrsf' or 'none', got {self.filter!r}")
        if not (0.0 < self.gamma_safety < 1.0):
            raise ValueError(f"gamma_safety must be in (0, 1), got {self.gamma_safety!r}")
        if not (0.0 < self.gamma < 1.0):
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))

    def describe(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d
