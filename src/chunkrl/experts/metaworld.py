"""MetaWorld's shipped scripted policies, wrapped to act on chunkrl observations."""

from __future__ import annotations

import warnings

import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.envs.metaworld import STATE_DIM


class MetaWorldExpert:
    """Scripted policy for one task. `act(obs)` takes a chunkrl observation (state + one-hot).

    The scripts often emit actions outside [-1, 1] (5-37 % of components, measured); we clip
    so that what is stored is exactly what the env executed.
    """

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise EnvError(f"no scripted MetaWorld expert for {task!r}")
        self.task = task
        self._policy = ENV_POLICY_MAP[task]()

    def act(self, obs: np.ndarray) -> np.ndarray:
        state = np.asarray(obs[:STATE_DIM], dtype=np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            action = self._policy.get_action(state)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def make_expert(env_name: str, task: str):
    """The scripted expert for `task` of env `env_name`."""
    if env_name.startswith("metaworld/"):
        return MetaWorldExpert(task)
    raise EnvError(f"no scripted expert for env {env_name!r}")
