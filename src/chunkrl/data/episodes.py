"""An episode in memory: what a dataset stores and what rollouts produce."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UNKNOWN_SEED", "Episode"]

UNKNOWN_SEED = -1
"""`Episode.seed` of an episode whose env seed is not known (a dataset from elsewhere)."""


@dataclass
class Episode:
    """One trajectory. `obs` is `(T, obs_dim)` (the observation each action was taken in),
    `actions` `(T, action_dim)`, `rewards` and `dones` `(T,)`. `executed_actions`, when set,
    is what the env actually ran where it differs from the label in `actions` (demos
    collected with injected noise: the label is the expert's clean action). `seed`: the env
    seed its reset used (`UNKNOWN_SEED` when not known)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    task: str
    task_index: int
    seed: int
    success: bool
    executed_actions: np.ndarray | None = None

    @property
    def length(self) -> int:
        return len(self.actions)
