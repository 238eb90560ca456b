"""The self-BC demonstration buffer of seed 000 (SPEC §1).

Holds `(obs, chunk, mask)` samples with the task they belong to. It starts with the expert
demos (every step's window, as in BC) and, after each episode, admits the agent's own
trajectory — the actions it actually executed, as a window at every step, like the demos — if
the episode succeeded and its length is at most `limit[task]` (by default the task's longest
expert demo).

Eviction rule: expert demos are never evicted; when the buffer holds more than `capacity`
samples, whole agent episodes are dropped, oldest first. So the buffer drifts from expert
data toward the agent's own fast successes while staying bounded.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from chunkrl.core.errors import ConfigError
from chunkrl.data import Episode
from chunkrl.data.windows import chunk_indices


class DemoBuffer:
    def __init__(
        self,
        obs_dim: int,
        horizon: int,
        action_dim: int,
        capacity: int = 200_000,
    ):
        self.obs_dim, self.horizon, self.action_dim = obs_dim, horizon, action_dim
        self.capacity = capacity
        self.limits: dict[int, int] = {}
        self._expert: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._agent: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._agent_size = 0
        self._expert_size = 0
        self.admitted = 0
        self.rejected = 0
        self.rejected_too_long = 0  # successes turned away by the length rule
        self.rejected_no_room = 0  # successes too big to sit beside the expert demos
        self._cache: tuple[torch.Tensor, ...] | None = None

    # --- filling --------------------------------------------------------------------------
    def add_expert(self, episodes: list[Episode], limits: dict[int, int] | None = None) -> None:
        """Preload expert episodes; the admission limit per task defaults to its longest demo."""
        for ep in episodes:
            idx, mask = chunk_indices(ep.length, self.horizon)
            self._expert.append(
                (
                    ep.obs.astype(np.float32),
                    ep.actions[idx].astype(np.float32),
                    mask,
                    np.full(ep.length, ep.task_index),
                )
            )
            self._expert_size += ep.length
            self.limits[ep.task_index] = max(self.limits.get(ep.task_index, 0), ep.length)
        if limits:
            self.limits.update(limits)
        if self._expert_size > self.capacity:
            raise ConfigError(
                f"demo buffer capacity {self.capacity} is below the "
                f"{self._expert_size} expert samples"
            )
        self._cache = None

    def admits(self, task_index: int, success: bool, length: int) -> bool:
        """The admission rule: a success no longer than the task's limit."""
        return success and length <= self.limits.get(task_index, 0)

    def add_trajectory(
        self, task_index: int, success: bool, length: int, obs: np.ndarray, actions: np.ndarray
    ) -> bool:
        """Offer one finished agent episode as its steps: `obs` `(L, obs_dim)`, the executed
        `actions` `(L, A)`; it enters as a window at every step (padded and masked at the end)."""
        idx, mask = chunk_indices(len(actions), self.horizon)
        return self.add_episode(task_index, success, length, obs, actions[idx], mask)

    def add_episode(
        self,
        task_index: int,
        success: bool,
        length: int,
        obs: np.ndarray,
        chunks: np.ndarray,
        mask: np.ndarray,
    ) -> bool:
        """Offer one finished agent episode as windows: `obs` `(C, obs_dim)` at each window's
        start, `chunks` `(C, k, A)` executed actions, `mask` `(C, k)` the steps that ran."""
        if not self.admits(task_index, success, length):
            self.rejected += 1
            self.rejected_too_long += int(success)
            return False
        if self._expert_size + len(obs) > self.capacity:  # it would evict itself at once
            self.rejected += 1
            self.rejected_no_room += 1
            return False
        self._agent.append(
            (
                obs.astype(np.float32),
                chunks.astype(np.float32),
                mask.astype(bool),
                np.full(len(obs), task_index),
            )
        )
        self._agent_size += len(obs)
        while self._agent and self._expert_size + self._agent_size > self.capacity:
            self._drop_oldest()
        self.admitted += 1
        self._cache = None
        return True

    def _drop_oldest(self) -> None:
        _, _, mask, _ = self._agent.popleft()
        self._agent_size -= len(mask)

    # --- using ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._expert_size + self._agent_size

    @property
    def agent_fraction(self) -> float:
        return self._agent_size / max(len(self), 1)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        if self._cache is None:
            parts = self._expert + list(self._agent)
            self._cache = tuple(
                torch.as_tensor(np.concatenate([p[j] for p in parts])) for j in range(4)
            )
        return self._cache

    def sample(self, batch_size: int, generator: torch.Generator):
        """`(obs (B, D), chunks (B, k, A) env units, mask (B, k))`, uniform over windows."""
        obs, chunks, mask, _ = self.tensors()
        idx = torch.randint(len(obs), (batch_size,), generator=generator)
        return obs[idx], chunks[idx], mask[idx]

    # --- checkpointing ----------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Agent episodes and counters as tensors (expert part is rebuilt from the dataset):
        the episodes' samples end to end in one tensor per field, with each episode's length,
        so a checkpoint holds a handful of tensors, not four per episode."""
        out = {
            "counters": torch.tensor(
                [
                    self.admitted,
                    self.rejected,
                    len(self._agent),
                    self.rejected_too_long,
                    self.rejected_no_room,
                ]
            ),
            "agent.lengths": torch.tensor([len(ep[0]) for ep in self._agent], dtype=torch.long),
        }
        shapes = ((self.obs_dim,), (self.horizon, self.action_dim), (self.horizon,), ())
        dtypes = (np.float32, np.float32, bool, np.int64)
        for j, field in enumerate(("obs", "chunks", "mask", "task")):
            parts = [ep[j] for ep in self._agent]
            empty = np.zeros((0, *shapes[j]), dtypes[j])
            out[f"agent.{field}"] = torch.as_tensor(np.concatenate(parts) if parts else empty)
        out["limits"] = torch.tensor(sorted(self.limits.items())).reshape(-1, 2)
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        counters = [int(x) for x in tensors["counters"]]
        self.admitted, self.rejected, n = counters[:3]
        self.rejected_too_long = counters[3]
        self.rejected_no_room = counters[4] if len(counters) > 4 else 0  # not counted before
        while self._agent:
            self._drop_oldest()
        fields = ("obs", "chunks", "mask", "task")
        if "agent.lengths" in tensors:
            ends = np.cumsum(tensors["agent.lengths"].numpy())
            split = [np.split(tensors[f"agent.{f}"].numpy(), ends[:-1]) for f in fields]
            episodes = list(zip(*split)) if n else []
        else:  # checkpoints written before: four tensors per episode
            episodes = [tuple(tensors[f"agent.{i}.{f}"].numpy() for f in fields) for i in range(n)]
        for ep in episodes:
            self._agent.append(ep)
            self._agent_size += len(ep[0])
        self.limits = {int(k): int(v) for k, v in tensors["limits"].tolist()}
        self._cache = None
