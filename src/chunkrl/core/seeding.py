"""One seed drives numpy, torch and Python's `random`; RNG state can be saved for resume.

torch is imported where it is used: env workers (Ray actors start as fresh processes) import
this module through `chunkrl.envs` and never need torch (1.7 s of imports here)."""

from __future__ import annotations

import base64
import random
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

# Goal seeds at or above this are reserved for evaluation; demos, training resets and
# auto-resets never draw them.
EVAL_SEED_BASE = 1_000_000


def episode_seed(seed: int | None, options: dict, np_random: np.random.Generator) -> int:
    """The goal (or object-pose) seed of an env's next episode: `options["goal_seed"]`, else
    `reset(seed=...)`, else a draw from the env's own generator (below the eval seeds)."""
    if "goal_seed" in options:
        return int(options["goal_seed"])
    if seed is not None:
        return int(seed)
    return int(np_random.integers(EVAL_SEED_BASE))


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block on `n` torch threads, then restore the caller's count. The count is
    part of a result: parallel reductions add in another order, and a closed-loop rollout
    turns the last-bit difference into another trajectory."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def seed_everything(seed: int) -> np.random.Generator:
    """Seed the global RNGs and return a fresh numpy Generator for explicit use."""
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def rng_state(np_rng: np.random.Generator | None = None) -> dict[str, Any]:
    """JSON-serialisable snapshot of every RNG that affects a run (for checkpoints)."""
    import torch

    state = {
        "torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
        "numpy_global": _encode(np.random.get_state()),
        "python": _encode(random.getstate()),
    }
    if np_rng is not None:
        state["numpy_generator"] = np_rng.bit_generator.state
    return state


def set_rng_state(state: dict[str, Any], np_rng: np.random.Generator | None = None) -> None:
    import torch

    raw = np.frombuffer(base64.b64decode(state["torch"]), dtype=np.uint8).copy()
    torch.set_rng_state(torch.from_numpy(raw))
    np.random.set_state(_decode(state["numpy_global"]))
    random.setstate(_decode(state["python"]))
    if np_rng is not None and "numpy_generator" in state:
        np_rng.bit_generator.state = state["numpy_generator"]


# Python/numpy global states are tuples of ints and arrays; they never come from a user file,
# only from our own checkpoints, but we still avoid unpickling by storing them as JSON lists.
def _encode(state: Any) -> Any:
    if isinstance(state, tuple):
        return {"__tuple__": [_encode(s) for s in state]}
    if isinstance(state, np.ndarray):
        return {"__ndarray__": state.tolist(), "dtype": str(state.dtype)}
    return state


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict) and "__tuple__" in obj:
        return tuple(_decode(s) for s in obj["__tuple__"])
    if isinstance(obj, dict) and "__ndarray__" in obj:
        return np.array(obj["__ndarray__"], dtype=obj["dtype"])
    return obj


__all__ = ["seed_everything", "rng_state", "set_rng_state"]
