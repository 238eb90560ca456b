"""An episode in memory: what a dataset stores and what rollouts produce."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Goal seeds at or above this are reserved for evaluation; demos and training never use them.
EVAL_SEED_BASE = 1_000_000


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
