"""Failed-goal replay: train more on the goals the policy fails.

Held-out evaluation on MT10 fails on the tails of each task's goal distribution (reach goals
at the far edge of the box, peg positions the policy rarely meets), and uniform goal sampling
visits those tails as rarely in training as the tails are wide. In the spirit of prioritized
level replay (Jiang et al. 2021), the trainer remembers, per task, the goal seeds of training
episodes that failed; an env starting a new episode then replays one of them with probability
`prob` instead of drawing a fresh goal. A replayed goal leaves the store once a replay solves it,
or after `max_tries` failed replays (some goals even the expert fails), and each task keeps at
most `capacity` goals (oldest dropped first). Training goal seeds are drawn below
`EVAL_SEED_BASE`, so held-out evaluation goals are never stored or replayed.

The store is plain ints, saved in the training state's JSON (resume continues identically).
"""

from __future__ import annotations

import numpy as np

from chunkrl.algos.starts import Start
from chunkrl.core import EVAL_SEED_BASE
from chunkrl.core.errors import ConfigError


class FailedGoalReplay:
    """An `EpisodeStarts` source that always answers: a replayed or a fresh goal."""

    def __init__(self, prob: float, max_tries: int = 3, capacity: int = 64):
        if not 0 <= prob <= 1:
            raise ConfigError(f"starts.goal_replay must be in [0, 1], got {prob}")
        if min(max_tries, capacity) < 1:
            raise ConfigError(f"max_tries and capacity must be >= 1, got {max_tries}, {capacity}")
        self.prob, self.max_tries, self.capacity = prob, max_tries, capacity
        # task -> {goal seed: failed replays so far}; dicts keep insertion order
        self.goals: dict[int, dict[int, int]] = {}
        self.replayed = 0  # episodes that replayed a stored goal
        self.solved = 0  # stored goals later solved (by a replay, or a fresh draw of that seed)
        self.dropped = 0  # stored goals given up after max_tries failed replays, or evicted

    def __len__(self) -> int:
        return sum(len(g) for g in self.goals.values())

    def next_goal(self, task: int, rng: np.random.Generator, fresh_high: int) -> tuple[int, bool]:
        """The goal seed of `task`'s next episode and whether it is a replay: with probability
        `prob` (and a non-empty store) a uniformly chosen stored goal, else a fresh seed in
        `[0, fresh_high)`, drawn from `rng` (the fresh seed is drawn even when a stored goal
        is used)."""
        fresh = int(rng.integers(fresh_high))
        replay = rng.random() < self.prob
        stored = self.goals.get(task)
        if replay and stored:
            seeds = list(stored)
            return seeds[int(rng.integers(len(seeds)))], True
        return fresh, False

    def next(self, task: int, rng: np.random.Generator) -> Start:
        seed, replayed = self.next_goal(task, rng, EVAL_SEED_BASE)
        return Start(seed, "replay" if replayed else "fresh")

    def on_episode_end(self, task: int, start: Start, success: bool) -> None:
        if not start.from_demo:  # a demo start's goal is the demo's, not a training goal
            self.record(task, start.seed, success, start.source == "replay")

    def record(self, task: int, goal: int, success: bool, replayed: bool) -> None:
        """Fold in a finished training episode of `task` on goal seed `goal`."""
        stored = self.goals.setdefault(task, {})
        if replayed:
            self.replayed += 1
        if goal in stored:
            if success:
                del stored[goal]
                self.solved += 1
            elif replayed:
                stored[goal] += 1
                if stored[goal] >= self.max_tries:
                    del stored[goal]
                    self.dropped += 1
            return
        if not success:
            stored[goal] = 0
            if len(stored) > self.capacity:
                del stored[next(iter(stored))]
                self.dropped += 1

    def state(self) -> dict:
        return {
            "goals": {str(t): [[g, f] for g, f in d.items()] for t, d in self.goals.items()},
            "counters": [self.replayed, self.solved, self.dropped],
        }

    def load_state(self, state: dict) -> None:
        self.goals = {int(t): {int(g): int(f) for g, f in d} for t, d in state["goals"].items()}
        self.replayed, self.solved, self.dropped = (int(x) for x in state["counters"])
