"""An episode in memory: what a dataset stores and what rollouts produce."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chunkrl.core.seeding import EVAL_SEED_BASE

__all__ = ["EVAL_SEED_BASE", "Episode"]


@dataclass
class Episode:
    """One trajectory. `obs` is `(T, obs_dim)` (the observation each action was taken in),
    `actions` `(T, action_dim)`, `rewards` and `dones` `(T,)`."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    task: str
    task_index: int
    seed: int
    success: bool

    @property
    def length(self) -> int:
        return len(self.actions)
