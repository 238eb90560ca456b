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
    seed its reset used (`UNKNOWN_SEED` when not known). `final_obs`, when known, is the
    observation after the last action (`(obs_dim,)`): with `obs[1:]` it makes robomimic's
    `next_obs`, which its offline-RL algorithms read."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    task: str
    task_index: int
    seed: int
    success: bool
    executed_actions: np.ndarray | None = None
    final_obs: np.ndarray | None = None

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def next_obs(self) -> np.ndarray | None:
        """`(T, obs_dim)`: the observation each action led to (None without `final_obs`)."""
        if self.final_obs is None:
            return None
        return np.concatenate([self.obs[1:], self.final_obs[None]], axis=0)
