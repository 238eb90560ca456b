"""`ChunkedEnv`: execute a whole `(h, action_dim)` chunk as one step."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.envs.wrappers import TaskEnvWrapper


@dataclass
class ChunkStep:
    """What one chunk did. `rewards` has one entry per step actually run (`steps` of them)."""

    obs: np.ndarray
    rewards: np.ndarray
    reward_sum: float  # sum_i gamma^i r_i over the steps run
    steps: int
    terminated: bool
    truncated: bool
    success: bool  # any step of the chunk reported success
    info: dict[str, Any]


def discounted_sum(rewards: np.ndarray, gamma: float) -> float:
    """`sum_i gamma^i r_i`, elementwise then `np.sum`: one fixed summation order whatever
    numpy's dot would dispatch to (the chunk vector env's workers use it too)."""
    return float(np.sum(np.asarray(rewards) * gamma ** np.arange(len(rewards))))


def step_success(env: gym.Env, info: dict) -> bool:
    """A suite env's step reports `info["success"]` (docs/adding.md, step 3); without it an
    evaluation would count 0 % and PPO never pay its success bonus, so it is an error."""
    if "success" not in info:
        raise EnvError(
            f"{type(env.unwrapped).__name__}.step's info has no 'success' "
            "(docs/adding.md, step 3: every step reports it)"
        )
    return bool(info["success"])


class ChunkedEnv(TaskEnvWrapper):
    """Runs each chunk until it ends or the episode terminates/truncates.

    `step(chunk)` follows gymnasium's 5-tuple: the reward is the discounted in-chunk sum
    `sum_i gamma^i r_{t+i}`, and `info` carries `rewards` (per step), `steps` (how many ran) and
    `success`. `step_chunk` returns the same as a `ChunkStep`. A chunk of shape
    `(n, action_dim)` with any `n >= 1` is accepted, so executors can run part of a chunk.
    """

    def __init__(self, env: gym.Env, chunk_size: int, gamma: float = 0.99):
        super().__init__(env)
        if chunk_size < 1:
            raise EnvError(f"chunk_size must be >= 1, got {chunk_size}")
        self.chunk_size = chunk_size
        self.gamma = gamma
        (act_dim,) = env.action_space.shape
        self.action_space = gym.spaces.Box(
            np.repeat(env.action_space.low[None], chunk_size, 0),
            np.repeat(env.action_space.high[None], chunk_size, 0),
            dtype=np.float32,
        )
        self._act_dim = act_dim

    def step_chunk(self, chunk: np.ndarray) -> ChunkStep:
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or chunk.shape[1] != self._act_dim or len(chunk) < 1:
            raise EnvError(
                f"chunk must have shape (n, {self._act_dim}) with n >= 1, got {chunk.shape}"
            )
        rewards = []
        terminated = truncated = success = False
        obs, info = None, {}
        for action in chunk:
            obs, r, terminated, truncated, info = self.env.step(action)
            rewards.append(r)
            success = success or bool(info.get("success", False))
            if terminated or truncated:
                break
        rewards = np.asarray(rewards, dtype=np.float32)
        return ChunkStep(
            obs=obs,
            rewards=rewards,
            reward_sum=discounted_sum(rewards, self.gamma),
            steps=len(rewards),
            terminated=bool(terminated),
            truncated=bool(truncated),
            success=success,
            info=info,
        )

    def step(self, chunk):
        out = self.step_chunk(chunk)
        info = dict(out.info, rewards=out.rewards, steps=out.steps, success=out.success)
        return out.obs, out.reward_sum, out.terminated, out.truncated, info
