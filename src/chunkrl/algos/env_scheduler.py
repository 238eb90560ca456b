"""Which of the built envs run: all of them, or a share per task that follows its failures.

A scheduler answers `active_envs()` (pool env ids, grouped task by task) and learns from
`record(task, success)`. `boundary(iteration)` says whether this iteration re-divides the envs;
then `reschedule()` folds in what was recorded and the envs it returns start fresh episodes.
"""

from __future__ import annotations

import numpy as np

from chunkrl.algos.task_sampling import TaskAllocator


class AllEnvs:
    """Uniform sampling: every env of the pool runs, always."""

    def __init__(self, num_envs: int):
        self._ids = np.arange(num_envs)

    def boundary(self, iteration: int) -> bool:
        return False

    def active_envs(self) -> np.ndarray:
        return self._ids

    def reschedule(self) -> np.ndarray:
        return self._ids

    def record(self, task: int, success: bool) -> None:
        pass

    def counts(self) -> dict[int, int]:
        return {}  # nothing to log: the split never changes

    def state(self) -> dict:
        return {}

    def load_state(self, state: dict) -> None:
        pass


class AdaptiveTasks:
    """Adaptive task sampling (algos/task_sampling.py) re-divided every `every` iterations."""

    def __init__(self, pool_tasks, pool_workers, num_active: int, floor: float, every: int):
        self.allocator = TaskAllocator(pool_tasks, pool_workers, num_active, floor=floor)
        self.every = every
        self._active = self.allocator.active_ids()

    def boundary(self, iteration: int) -> bool:
        return iteration % self.every == 0

    def active_envs(self) -> np.ndarray:
        return self._active

    def reschedule(self) -> np.ndarray:
        self.allocator.update()
        self._active = self.allocator.active_ids()
        return self._active

    def record(self, task: int, success: bool) -> None:
        self.allocator.record(task, success)

    def counts(self) -> dict[int, int]:
        """Active envs per task index (for logging)."""
        return dict(zip(self.allocator.labels, self.allocator.counts().tolist()))

    def state(self) -> dict:
        return {**self.allocator.state(), "active": self._active.tolist()}

    def load_state(self, state: dict) -> None:
        self.allocator.load_state(state)
        self._active = np.asarray(state["active"], int)
