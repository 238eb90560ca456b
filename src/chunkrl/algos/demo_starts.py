"""Starts from demo states with a backward curriculum, for tasks the agent cannot start.

From 2 demos some tasks (peg-insert-side) never succeed in training, so PPO has no success to
reinforce and the self-BC buffer nothing to admit. After Salimans & Chen (2018, "Learning
Montezuma's Revenge from a single demonstration"): a training episode may instead start late in
one of the task's expert demos — the env resets on the demo's goal seed and replays the demo's
first `L - back` actions (MetaWorld is deterministic, so this reaches the demo's state without
a state restore) — and the agent plays from there. Per task, `back` starts at `stride` steps
before the demo's end; once `threshold` of the last `window` demo starts at this `back`
succeed, it moves `stride` steps earlier, until it covers the whole demo and the task's demo
starts stop (its episodes start from the reset, like any other). Only starts drawn at the current
`back` count: the collector draws an env's next start an episode ahead, so without that the
outcomes of the previous level would decide the next move.

The replayed actions are not env steps of the run (no policy decision, no reward, no sample):
like a state restore, only simulator time.
"""

from __future__ import annotations

import numpy as np

from chunkrl.algos.starts import Start
from chunkrl.core import ConfigError


class DemoStartCurriculum:
    """An `EpisodeStarts` source: a demo start with probability `prob`, else None."""

    def __init__(
        self,
        prob: float,
        demos: dict[int, list[tuple[int, np.ndarray]]],
        stride: int = 10,
        window: int = 10,
        threshold: float = 0.5,
    ):
        """`demos[task]`: that task's expert demos as (goal seed, actions `(L, action_dim)`)."""
        if not 0 < prob <= 1:
            raise ConfigError(f"demo_starts must be in (0, 1], got {prob}")
        if stride < 1 or window < 1:
            raise ConfigError(f"demo_start_stride and window must be >= 1, got {stride}, {window}")
        self.prob, self.stride, self.window, self.threshold = prob, stride, window, threshold
        self.demos = {t: d for t, d in demos.items() if d}
        self.longest = {t: max(len(a) for _, a in d) for t, d in self.demos.items()}
        self.back = {t: stride for t in self.demos}  # steps before the demo's end
        self.outcomes: dict[int, list[bool]] = {t: [] for t in self.demos}
        self.starts = 0  # demo starts handed out so far

    def active(self, task: int) -> bool:
        """Whether the task's curriculum still runs (its starts do not yet cover every demo)."""
        return task in self.demos and self.back[task] < self.longest[task]

    def next_start(self, task: int, rng: np.random.Generator) -> tuple[int, np.ndarray] | None:
        """With probability `prob` (while the task's curriculum runs): a demo's goal seed and
        the actions to replay; otherwise None (a fresh or replayed goal)."""
        if not self.active(task) or rng.random() >= self.prob:
            return None
        seed, actions = self.demos[task][int(rng.integers(len(self.demos[task])))]
        self.starts += 1
        return seed, actions[: max(0, len(actions) - self.back[task])]

    def next(self, task: int, rng: np.random.Generator) -> Start | None:
        start = self.next_start(task, rng)
        return None if start is None else Start(start[0], "demo", start[1], self.back[task])

    def on_episode_end(self, task: int, start: Start, success: bool) -> None:
        if start.from_demo:
            self.record(task, success, start.level)

    def record(self, task: int, success: bool, level: int | None = None) -> None:
        """The outcome of a demo start of `task` drawn at `level` (None: the current one);
        every `window` outcomes at the current level decide the next move."""
        if level is not None and level != self.back[task]:
            return  # drawn before the last move
        out = self.outcomes[task]
        out.append(bool(success))
        if len(out) >= self.window:
            if np.mean(out) >= self.threshold:
                self.back[task] += self.stride
            out.clear()

    def state(self) -> dict:
        return {
            "back": {str(t): b for t, b in self.back.items()},
            "outcomes": {str(t): o for t, o in self.outcomes.items()},
            "starts": self.starts,
        }

    def load_state(self, state: dict) -> None:
        self.back = {int(t): int(b) for t, b in state["back"].items()}
        self.outcomes = {int(t): [bool(x) for x in o] for t, o in state["outcomes"].items()}
        self.starts = int(state["starts"])
