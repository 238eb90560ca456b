"""Adaptive task sampling for multi-task PPO: more rollouts for the tasks that fail more.

On MT10 half the tasks are solved from the start and the env steps they take are wasted. With
`task_sampling="adaptive"` the trainer builds a *pool* of `max_envs_per_task` envs per task but
runs only `envs_per_task * num_tasks` of them (the same budget as uniform sampling). Every
`reschedule_every` iterations it re-divides those active slots (their envs start fresh
episodes): every task keeps at least one env, and the rest go one at a time to the task with
the largest `weight / (envs + 1)` (D'Hondt's rule), with `weight = max(1 - success, floor)`
from an exponential moving average of each task's training success. A task's envs are taken
alternately from the worker processes, so the workers stay evenly loaded whatever the split.
"""

from __future__ import annotations

import numpy as np


class TaskAllocator:
    def __init__(
        self,
        pool_tasks: np.ndarray,
        pool_workers: np.ndarray,
        num_active: int,
        floor: float = 0.05,
        ema: float = 0.5,
    ):
        """`pool_tasks[i]` / `pool_workers[i]`: task index and worker process of pool env i.
        Tasks are whatever indices appear in `pool_tasks` (a subset of a suite is fine)."""
        pool_tasks, pool_workers = np.asarray(pool_tasks), np.asarray(pool_workers)
        self.labels = [int(t) for t in np.unique(pool_tasks)]
        self._pos = {t: j for j, t in enumerate(self.labels)}
        self.num_tasks, self.num_active = len(self.labels), num_active
        self.floor, self.alpha = floor, ema
        # each task's pool envs, ordered so that consecutive picks alternate between workers
        self.order: list[list[int]] = []
        for t in self.labels:
            ids = np.flatnonzero(pool_tasks == t)
            rank = np.zeros(len(ids), int)
            for w in np.unique(pool_workers[ids]):
                on_w = pool_workers[ids] == w
                rank[on_w] = np.arange(on_w.sum())
            self.order.append([int(i) for i in ids[np.lexsort((pool_workers[ids], rank))]])
        if num_active < self.num_tasks:
            raise ValueError(f"{num_active} active envs cannot cover {self.num_tasks} tasks")
        self.success = np.full(self.num_tasks, np.nan)  # EMA of training success; nan = no data
        self.window = np.zeros((self.num_tasks, 2))  # successes, episodes since the last boundary

    def record(self, task: int, success: bool) -> None:
        self.window[self._pos[task]] += (float(success), 1.0)

    def update(self) -> None:
        """Fold the episodes since the last boundary into the moving average."""
        for t, (s, n) in enumerate(self.window):
            if n > 0:
                rate, old = s / n, self.success[t]
                self.success[t] = rate if np.isnan(old) else old + self.alpha * (rate - old)
        self.window[:] = 0.0

    def weights(self) -> np.ndarray:
        s = np.nan_to_num(self.success, nan=0.0)
        return np.maximum(1.0 - s, self.floor)

    def counts(self) -> np.ndarray:
        """Active envs per task, in `labels` order (sums to `num_active`, at least 1 each,
        at most the task's pool)."""
        w = self.weights()
        cap = np.array([len(o) for o in self.order])
        c = np.ones(self.num_tasks, int)
        for _ in range(min(self.num_active, int(cap.sum())) - self.num_tasks):
            score = np.where(c < cap, w / (c + 1), -np.inf)
            c[int(np.argmax(score))] += 1
        return c

    def active_ids(self, counts: np.ndarray | None = None) -> np.ndarray:
        """Pool env ids to run until the next boundary, grouped task by task (`counts`: the
        result of `counts()`, if the caller already has it)."""
        counts = self.counts() if counts is None else counts
        return np.array([i for t, n in enumerate(counts) for i in self.order[t][:n]])

    def state(self) -> dict:
        return {
            "success": [None if np.isnan(x) else float(x) for x in self.success],
            "window": self.window.tolist(),
        }

    def load_state(self, state: dict) -> None:
        self.success = np.array([np.nan if x is None else x for x in state["success"]], float)
        self.window = np.array(state["window"], float)
