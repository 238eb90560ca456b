"""Gymnasium wrappers that change what an env pays, not how it simulates.

Wrappers here forward the attributes chunkrl reads off a task env (`task`, `task_index`,
`goal_seed`): gymnasium 1.x wrappers no longer forward unknown attributes, and
`ChunkVecEnv` and the data collector read them with `getattr`.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError


class TaskEnvWrapper(gym.Wrapper):
    """A wrapper that still looks like a chunkrl task env (an inner env without the
    attribute raises AttributeError, so `getattr(env, "task", None)` keeps working)."""

    @property
    def task(self):
        return self.env.task

    @property
    def task_index(self):
        return self.env.task_index

    @property
    def goal_seed(self):
        return self.env.goal_seed


class RewardShaping(TaskEnvWrapper):
    """`reward = base * scale`, plus `success_bonus` on the step that ends the
    episode by termination (success). `base` is the env's own reward (`mode="dense"`; the
    shaped reward for MetaWorld) or 1 on a success step and 0 otherwise (`"sparse"`, read
    from `info["success"]`).

    Dense reward plus a bonus of `r_max / (1 - gamma)` makes ending the episode as good as
    staying at the goal forever, so the agent is not paid to dawdle.
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "dense",
        scale: float = 1.0,
        success_bonus: float = 0.0,
    ):
        super().__init__(env)
        if mode not in ("dense", "sparse"):
            raise EnvError(f"reward_mode must be 'dense' or 'sparse', got {mode!r}")
        self.mode = mode
        self.scale = float(scale)
        self.success_bonus = float(success_bonus)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        # in this order and in the reward's own type (MetaWorld returns a float32 on some
        # steps; NumPy then computes in float32), so recorded runs match bit for bit
        base = float(info.get("success", False)) if self.mode == "sparse" else reward
        reward = base * self.scale
        if terminated and info.get("success", False):  # not for a failure that ends it
            reward += self.success_bonus
        return obs, float(reward), terminated, truncated, info


class ObsHistory(TaskEnvWrapper):
    """The last `frames` observations as one flat vector, oldest first; at reset the first
    observation fills every slot (as `data.windows.stack_frames` does for training)."""

    def __init__(self, env: gym.Env, frames: int):
        super().__init__(env)
        if frames < 1:
            raise EnvError(f"obs_frames must be >= 1, got {frames}")
        self.frames = int(frames)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            np.tile(space.low, frames), np.tile(space.high, frames), dtype=space.dtype
        )
        self._stack: deque = deque(maxlen=frames)

    def _obs(self) -> np.ndarray:
        return np.concatenate(list(self._stack))

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._stack.extend([obs] * self.frames)
        return self._obs(), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._stack.append(obs)
        return self._obs(), reward, terminated, truncated, info


class Perturbation(TaskEnvWrapper):
    """An outside push every step: the env moves its object by `scale` along (+x, +y) —
    Bidirectional Decoding's Push-T perturbation (Liu et al. 2024: the block moved by
    (P, P) pixels a step), for any env with a `perturb(p)` method (Push-T: pixels). The push
    comes just before each action's physics, so the observation and reward the step returns
    see it (BID pushes after the physics and before the reward: the same sequence, one
    physics step earlier)."""

    def __init__(self, env: gym.Env, scale: float):
        super().__init__(env)
        if not hasattr(env.unwrapped, "perturb"):
            raise EnvError(f"{type(env.unwrapped).__name__} has no perturb(p): cannot perturb it")
        self.scale = float(scale)

    def step(self, action):
        if self.scale:
            self.env.unwrapped.perturb(self.scale)
        return self.env.step(action)
