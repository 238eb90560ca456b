"""Chunk windows for training: one sample per step of every episode.

The window starting at step t holds actions t..t+h-1. Windows that run past the episode's
end are padded (with the last action) and masked, not dropped — otherwise the final steps of
every demo, where tasks are completed, would never be trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from chunkrl.core.errors import DatasetError
from chunkrl.data.episodes import Episode


@dataclass
class ChunkWindows:
    """All windows as tensors. `obs` `(N, obs_dim)`, `actions` `(N, h, A)`, `mask` `(N, h)`,
    `episode` `(N,)` the index of the episode each window came from."""

    obs: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor
    episode: torch.Tensor
    task_index: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(len(self), (batch_size,), generator=generator)
        return self.obs[idx], self.actions[idx], self.mask[idx]


def chunk_indices(length: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """For an episode of `length` steps: `(length, h)` action indices (clamped to the last
    step) and the `(length, h)` validity mask."""
    raw = np.arange(length)[:, None] + np.arange(h)[None, :]
    return np.minimum(raw, length - 1), raw < length


def stack_frames(obs: np.ndarray, frames: int) -> np.ndarray:
    """`(T, D)` -> `(T, frames * D)`: each step's last `frames` observations, oldest first,
    the first repeated before the episode began (as `envs.wrappers.ObsHistory` does)."""
    if frames == 1:
        return obs
    idx = np.maximum(np.arange(len(obs))[:, None] + np.arange(1 - frames, 1)[None], 0)
    return obs[idx].reshape(len(obs), -1)


def make_chunk_windows(episodes: list[Episode], chunk_size: int, frames: int = 1) -> ChunkWindows:
    if not episodes:
        raise DatasetError("no episodes to build chunk windows from")
    if chunk_size < 1:
        raise DatasetError(f"chunk_size must be >= 1, got {chunk_size}")
    obs, acts, masks, ep_ids, tasks = [], [], [], [], []
    for i, ep in enumerate(episodes):
        idx, mask = chunk_indices(ep.length, chunk_size)
        obs.append(stack_frames(ep.obs, frames))
        acts.append(ep.actions[idx])
        masks.append(mask)
        ep_ids.append(np.full(ep.length, i))
        tasks.append(np.full(ep.length, ep.task_index))
    return ChunkWindows(
        obs=torch.as_tensor(np.concatenate(obs), dtype=torch.float32),
        actions=torch.as_tensor(np.concatenate(acts), dtype=torch.float32),
        mask=torch.as_tensor(np.concatenate(masks)),
        episode=torch.as_tensor(np.concatenate(ep_ids)),
        task_index=torch.as_tensor(np.concatenate(tasks)),
    )
