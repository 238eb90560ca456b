"""The self-BC demonstration buffer of seed 000 (SPEC §1).

Holds `(obs, chunk, mask)` samples with the task they belong to. It starts with the expert
demos (every step's window, as in BC) and, after each episode, admits the agent's own
trajectory — the actions it actually executed, as a window at every step or one sample per
executed chunk (the caller builds them) — if the episode succeeded and its length is at most
`limit[task]` (by default the task's longest expert demo). With `admit_quantile = q` it must
also be no longer than the q-quantile of the lengths of that task's episodes already in the
buffer, so the bar rises as faster successes come in.

Eviction rule: expert demos are never evicted; when the buffer holds more than `capacity`
samples, whole agent episodes are dropped, oldest first. So the buffer drifts from expert
data toward the agent's own fast successes while staying bounded.
"""

from __future__ import annotations

from collections import Counter, deque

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
        admit_quantile: float | None = None,
    ):
        self.obs_dim, self.horizon, self.action_dim = obs_dim, horizon, action_dim
        self.capacity = capacity
        self.admit_quantile = admit_quantile
        # task -> Counter of episode lengths in the buffer (for the quantile rule)
        self._lengths: dict[int, Counter] = {}
        self.limits: dict[int, int] = {}
        self._expert: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._agent: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._agent_lengths: deque[int] = deque()  # episode length of each agent entry
        self._agent_size = 0
        self._expert_size = 0
        self.admitted = 0
        self.rejected = 0
        self.rejected_too_long = 0  # successes turned away by the length rule
        self._task_cache = None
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
            self._lengths.setdefault(ep.task_index, Counter())[ep.length] += 1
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
        """The admission rule: a success no longer than the task's limit (and quantile)."""
        if not success or length > self.limits.get(task_index, 0):
            return False
        if self.admit_quantile is None:
            return True
        return length <= self.length_quantile(task_index, self.admit_quantile)

    def length_quantile(self, task_index: int, q: float) -> float:
        """q-quantile (lower) of the lengths of the task's episodes in the buffer."""
        counts = self._lengths.get(task_index)
        if not counts:
            return float(self.limits.get(task_index, 0))
        values = sorted(counts)
        rank, seen = q * (sum(counts.values()) - 1), 0
        for v in values:
            seen += counts[v]
            if seen > rank:
                return float(v)
        return float(values[-1])

    def add_episode(
        self,
        task_index: int,
        success: bool,
        length: int,
        obs: np.ndarray,
        chunks: np.ndarray,
        mask: np.ndarray,
    ) -> bool:
        """Offer one finished agent episode in chunk form: `obs` `(C, obs_dim)` at each chunk
        start, `chunks` `(C, k, A)` executed actions, `mask` `(C, k)` the steps that ran."""
        if not self.admits(task_index, success, length):
            self.rejected += 1
            self.rejected_too_long += int(success)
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
        self._agent_lengths.append(int(length))
        self._lengths.setdefault(task_index, Counter())[int(length)] += 1
        while self._agent and self._expert_size + self._agent_size > self.capacity:
            self._drop_oldest()
        self.admitted += 1
        self._cache = None
        return True

    def _drop_oldest(self) -> None:
        _, _, mask, task = self._agent.popleft()
        self._agent_size -= len(mask)
        counts, length = self._lengths[int(task[0])], self._agent_lengths.popleft()
        counts[length] -= 1
        if not counts[length]:
            del counts[length]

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

    def sample(self, batch_size: int, generator: torch.Generator, balance_tasks: bool = False):
        """`(obs (B, D), chunks (B, k, A) env units, mask (B, k))`, uniform over windows, or
        with `balance_tasks` a uniform task first and then a uniform window of it (tasks with
        short episodes, e.g. reach, otherwise get a small share of every BC minibatch)."""
        obs, chunks, mask, task = self.tensors()
        if not balance_tasks:
            idx = torch.randint(len(obs), (batch_size,), generator=generator)
            return obs[idx], chunks[idx], mask[idx]
        order, starts, counts = self._task_index(task)
        pick = torch.randint(len(counts), (batch_size,), generator=generator)
        offset = (torch.rand(batch_size, generator=generator) * counts[pick]).long()
        idx = order[starts[pick] + offset.clamp(max=counts[pick] - 1)]
        return obs[idx], chunks[idx], mask[idx]

    def _task_index(self, task: torch.Tensor):
        """Windows sorted by task, each task's first position and count (cached with the
        tensors: rebuilt when the buffer changes)."""
        if self._task_cache is None or self._task_cache[0] is not task:
            order = torch.argsort(task, stable=True)
            _, counts = torch.unique_consecutive(task[order], return_counts=True)
            starts = torch.cumsum(counts, 0) - counts
            self._task_cache = (task, (order, starts, counts))
        return self._task_cache[1]

    # --- checkpointing ----------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Agent episodes and counters as tensors (expert part is rebuilt from the dataset)."""
        out = {
            "counters": torch.tensor(
                [self.admitted, self.rejected, len(self._agent), self.rejected_too_long]
            )
        }
        for i, (o, c, m, t) in enumerate(self._agent):
            out[f"agent.{i}.obs"] = torch.as_tensor(o)
            out[f"agent.{i}.chunks"] = torch.as_tensor(c)
            out[f"agent.{i}.mask"] = torch.as_tensor(m)
            out[f"agent.{i}.task"] = torch.as_tensor(t)
        out["agent_lengths"] = torch.tensor(list(self._agent_lengths), dtype=torch.long)
        out["limits"] = torch.tensor(sorted(self.limits.items())).reshape(-1, 2)
        return out

    def load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        counters = [int(x) for x in tensors["counters"]]
        self.admitted, self.rejected, n = counters[:3]
        # checkpoints from before the fourth counter resume with it at 0
        self.rejected_too_long = counters[3] if len(counters) > 3 else 0
        while self._agent:
            self._drop_oldest()
        lengths = tensors["agent_lengths"].tolist()
        for i in range(n):
            ep = tuple(tensors[f"agent.{i}.{k}"].numpy() for k in ("obs", "chunks", "mask", "task"))
            self._agent.append(ep)
            self._agent_lengths.append(int(lengths[i]))
            self._agent_size += len(ep[0])
            self._lengths.setdefault(int(ep[3][0]), Counter())[int(lengths[i])] += 1
        self.limits = {int(k): int(v) for k, v in tensors["limits"].tolist()}
        self._cache = None
