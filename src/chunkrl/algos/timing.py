"""Where a run's wall-clock goes: named phases timed around the trainer's steps.

    clock = PhaseClock()
    with clock.phase("rollout"):
        ...
    clock.split()   # {"rollout": s, ..., "other": s, "total": s}

Phases never nest; "other" is everything outside them (logging, bookkeeping, set-up).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class PhaseClock:
    def __init__(self) -> None:
        self.started = time.perf_counter()
        self.seconds: dict[str, float] = {}

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def restore(self, split: dict[str, float]) -> None:
        """Go on from a checkpoint's `split()`: a resumed run's timing covers the whole run
        (the time between the checkpoint and the kill is lost)."""
        self.seconds = {k: float(v) for k, v in split.items() if k not in ("other", "total")}
        self.started = time.perf_counter() - float(split.get("total", 0.0))

    def split(self) -> dict[str, float]:
        total = time.perf_counter() - self.started
        timed = sum(self.seconds.values())
        return {**self.seconds, "other": max(total - timed, 0.0), "total": total}

    def scalars(self) -> dict[str, float]:
        """TensorBoard scalars: seconds so far and share of the wall-clock, per phase."""
        split = self.split()
        total = max(split["total"], 1e-9)
        out = {f"time/{k}_s": v for k, v in split.items()}
        out.update({f"time/{k}_share": v / total for k, v in split.items() if k != "total"})
        return out

    @staticmethod
    def describe(split: dict[str, float]) -> str:
        """One line: `rollout 310 s (61 %), update 150 s (29 %), ... of 512 s`."""
        total = max(split["total"], 1e-9)
        parts = [
            f"{k} {v:.0f} s ({100 * v / total:.0f} %)"
            for k, v in sorted(split.items(), key=lambda kv: -kv[1])
            if k != "total"
        ]
        return f"{', '.join(parts)} of {split['total']:.0f} s"
