"""A fixed-capacity replay buffer of transitions with the margins of both states."""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    def __init__(self, obs_dim: int, capacity: int, rng: np.random.Generator):
        self.capacity, self.rng = int(capacity), rng
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.obs2 = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros(capacity, np.int64)
        self.rew = np.zeros(capacity, np.float32)
        self.term = np.zeros(capacity, bool)  #: terminated (no reward bootstrap)
        self.failed = np.zeros(capacity, bool)  #: g(s') < 0: the safety target uses g(s')
        self.g = np.zeros(capacity, np.float32)
        self.g2 = np.zeros(capacity, np.float32)
        self.n = 0
        self.i = 0

    def add(self, obs, act, rew, obs2, term, failed, g, g2) -> None:
        i = self.i
        self.obs[i], self.act[i], self.rew[i], self.obs2[i] = obs, act, rew, obs2
        self.term[i], self.failed[i], self.g[i], self.g2[i] = term, failed, g, g2
        self.i = (i + 1) % self.capacity
        self.n = min(self.n + 1, self.capacity)

    def __len__(self) -> int:
        return self.n

    def sample_numpy(self, batch: int) -> dict:
        """A uniform minibatch as numpy arrays (what the numpy safety update takes)."""
        idx = self.rng.integers(0, self.n, size=batch)
        return {"obs": self.obs[idx], "obs2": self.obs2[idx], "act": self.act[idx], "rew": self.rew[idx],
                "term": self.term[idx], "failed": self.failed[idx], "g": self.g[idx], "g2": self.g2[idx]}

    def sample(self, batch: int) -> dict:
        idx = self.rng.integers(0, self.n, size=batch)
        return {
            "obs": torch.from_numpy(self.obs[idx]),
            "obs2": torch.from_numpy(self.obs2[idx]),
            "act": torch.from_numpy(self.act[idx]),
            "rew": torch.from_numpy(self.rew[idx]),
            "term": torch.from_numpy(self.term[idx]),
            "failed": torch.from_numpy(self.failed[idx]),
            "g": torch.from_numpy(self.g[idx]),
            "g2": torch.from_numpy(self.g2[idx]),
        }
