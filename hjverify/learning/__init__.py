"""Discrete Soft Actor-Critic with a learned safety critic and a least-restrictive safety filter."""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig
from .filter import least_restrictive
from .train import TrainingResult, train

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "TrainingResult",
    "least_restrictive",
    "load_checkpoint",
    "save_checkpoint",
    "train",
]
