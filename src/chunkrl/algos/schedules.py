"""Loss-weight schedules."""

from __future__ import annotations

import math


def ppo_weight(env_steps: int, warmup_steps: float) -> float:
    """beta_t = tanh(t / T_warmup): imitation dominates early, RL takes over as the critic
    matures. `warmup_steps <= 0` means beta = 1 from the start."""
    if warmup_steps <= 0:
        return 1.0
    return math.tanh(env_steps / warmup_steps)


def linear(start, end, env_steps: int, total_steps: int):
    """`start` at 0 env steps to `end` at `total_steps`, held there after (works on tensors)."""
    frac = min(max(env_steps / max(total_steps, 1), 0.0), 1.0)
    return start + (end - start) * frac
