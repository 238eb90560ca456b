"""Episode starts: where each training episode begins.

The run, not the env, picks every training episode's start, so that the goals it trains on
can depend on what happened (failed goals replayed, demo-state curricula). An `EpisodeStarts`
source answers `next(task, rng)` with a `Start` or None ("not mine, ask the next source"),
learns from `on_episode_end`, and saves its state with the run. `Chain` tries its sources in
order; `FreshGoals` always answers, so it ends a chain.

    starts = Chain([DemoStartCurriculum(...), FailedGoalReplay(...), FreshGoals()])

A `Start` becomes the vector env's `ResetSpec` (the goal seed and any demo actions to replay
after the reset); its `source` says whether the episode's outcome counts as training success
(a demo start only teaches its curriculum).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from chunkrl.core import EVAL_SEED_BASE
from chunkrl.envs import ResetSpec


@dataclass(frozen=True, eq=False)  # holds an array: compared by identity
class Start:
    seed: int
    """Goal seed (training seeds lie below EVAL_SEED_BASE)."""
    source: str = "fresh"
    """fresh | replay | demo."""
    replay_actions: np.ndarray | None = None
    """Demo actions the env steps right after its reset (demo starts)."""
    level: int | None = None
    """A demo start's curriculum level when it was drawn (steps before the demo's end)."""

    @property
    def from_demo(self) -> bool:
        return self.source == "demo"

    def reset_spec(self) -> ResetSpec:
        return ResetSpec(self.seed, self.replay_actions)

    def to_json(self) -> list:
        actions = None if self.replay_actions is None else self.replay_actions.tolist()
        return [self.seed, self.source, actions, self.level]

    @staticmethod
    def from_json(x: list) -> Start:
        actions = None if x[2] is None else np.asarray(x[2], np.float32)
        level = None if len(x) < 4 or x[3] is None else int(x[3])  # older states: none
        return Start(int(x[0]), x[1], actions, level)


class EpisodeStarts(Protocol):
    def next(self, task: int, rng: np.random.Generator) -> Start | None: ...

    def on_episode_end(self, task: int, start: Start, success: bool) -> None: ...

    def state(self) -> dict: ...

    def load_state(self, state: dict) -> None: ...


class FreshGoals:
    """A new goal seed, uniform below the evaluation seeds."""

    def next(self, task: int, rng: np.random.Generator) -> Start:
        return Start(int(rng.integers(EVAL_SEED_BASE)))

    def on_episode_end(self, task: int, start: Start, success: bool) -> None:
        pass

    def state(self) -> dict:
        return {}

    def load_state(self, state: dict) -> None:
        pass


class Chain:
    """The first answer of `sources`, in order; every source sees every episode's end."""

    def __init__(self, sources: list):
        self.sources = list(sources)

    def next(self, task: int, rng: np.random.Generator) -> Start | None:
        for source in self.sources:
            start = source.next(task, rng)
            if start is not None:
                return start
        return None

    def on_episode_end(self, task: int, start: Start, success: bool) -> None:
        for source in self.sources:
            source.on_episode_end(task, start, success)

    def find(self, cls: type):
        """The chain's source of type `cls`, or None (for logging its counters)."""
        return next((s for s in self.sources if isinstance(s, cls)), None)

    def state(self) -> dict:
        return {type(s).__name__: s.state() for s in self.sources}

    def load_state(self, state: dict) -> None:
        for s in self.sources:
            s.load_state(state[type(s).__name__])
