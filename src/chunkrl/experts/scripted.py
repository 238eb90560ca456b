"""The scripted expert as a (closed-loop, h = 1) policy, so it is evaluated by the same
rollout code, on the same goals, with the same metrics as learned policies."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.envs import get_suite, make_env
from chunkrl.experts.registry import make_expert


@dataclass
class _Config:
    obs_dim: int
    action_dim: int
    env: str
    chunk_size: int = 1


class ScriptedPolicy:
    """Duck-types the part of `ChunkPolicy` that `evaluate` uses (`config`, `chunk_size`,
    `eval`, `predict`). In multi-task suites the task is read from the one-hot the
    observation ends with (its last `len(suite.tasks)` dims)."""

    chunk_size = 1

    def __init__(self, env_name: str, fixes: bool = True):
        suite = get_suite(env_name)
        env = make_env(env_name, task=suite.tasks[0])
        self.config = _Config(env.observation_space.shape[0], env.action_space.shape[0], env_name)
        env.close()
        self.experts = [make_expert(env_name, t, fixes) for t in suite.tasks]
        if any(hasattr(e, "reset") for e in self.experts):
            raise EnvError(
                f"the {env_name} experts plan once per episode and cannot run as a batched "
                "policy; `chunkrl collect` reports their success rate"
            )
        self.multitask = suite.multitask

    def eval(self):
        return self

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Observations `(B, obs_dim)` -> one-action chunks `(B, 1, action_dim)`."""
        obs = np.atleast_2d(obs)
        n = len(self.experts)
        tasks = obs[:, -n:].argmax(1) if self.multitask else np.zeros(len(obs), int)
        return np.stack([self.experts[t].act(o) for t, o in zip(tasks, obs)])[:, None]
