"""What several benchmark scripts share: the `mt10-500k` preset on one task's envs, the
hypervisor's steal share over a measurement, and writing a record with its date and machine."""

from __future__ import annotations

import copy
import json
import os
import platform
from dataclasses import replace
from datetime import date
from pathlib import Path

from chunkrl.algos import PPO_PRESETS, PPOConfig


def preset_on_one_task(
    init: Path, run_dir: Path, task: str = "reach-v3", envs: int = 16
) -> PPOConfig:
    """`mt10-500k` from `init` on `envs` envs of one MetaWorld task (uniform sampling)."""
    cfg = copy.deepcopy(PPO_PRESETS["mt10-500k"])
    cfg = replace(cfg, init=Path(init))
    cfg.run = replace(cfg.run, run_dir=run_dir, overwrite=True, progress=False)
    cfg.env = replace(
        cfg.env, tasks=(task,), envs_per_task=envs, max_envs_per_task=envs, task_sampling="uniform"
    )
    return cfg


def steal_ticks() -> tuple[int, int] | None:
    """(steal, all) CPU ticks so far from /proc/stat (Linux; None elsewhere)."""
    try:
        ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except OSError:
        return None
    return ticks[7], sum(ticks)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of the CPU time between two `steal_ticks()` the hypervisor took."""
    if before is None or after is None:
        return None
    return (after[0] - before[0]) / max(after[1] - before[1], 1)


def machine() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux) and how many cores this process sees."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {len(os.sched_getaffinity(0))} cores"


def write_record(record: dict, out: Path | None) -> None:
    """Add the date and machine, then write `out` (nothing when None)."""
    record.update(date=str(date.today()), machine=machine())
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=2) + "\n")
