"""MetaWorld's shipped scripted policies, wrapped to act on chunkrl observations."""

from __future__ import annotations

import warnings

import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.envs.metaworld import POSITION_SLICES, STATE_DIM
from chunkrl.experts.registry import register_expert

TCP_BELOW_HAND = 0.045
"""The TCP (between the finger pads, where reach success is measured) sits this far below
the hand position the observation reports (measured: 0.045 m, gripper pointing down)."""
TCP_AIMED_TASKS = ("reach-v3", "reach-wall-v3")
"""Scripts that steer the hand, not the TCP, onto the goal. MetaWorld's reach script then
converges 4.5 cm from the goal, 2-5 mm inside the 5 cm success radius (measured, 50 goals):
demos that only just succeed, and a cloned policy whose fixed point lies on the edge of
success. With `fixes` the script aims the hand 4.5 cm above the goal, so the TCP lands on it."""


class MetaWorldExpert:
    """Scripted policy for one task. `act(obs)` takes a chunkrl observation (state + one-hot).

    The scripts often emit actions outside [-1, 1] (5-37 % of components, measured); we clip
    so that what is stored is exactly what the env executed. `fixes=True` corrects the known
    flaw of the shipped reach scripts (`TCP_AIMED_TASKS`); `False` runs them as shipped.
    """

    def __init__(self, task: str, fixes: bool = True):
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            raise EnvError(f"no scripted MetaWorld expert for {task!r}")
        self.task = task
        self._policy = ENV_POLICY_MAP[task]()
        self.aim_tcp = fixes and task in TCP_AIMED_TASKS

    def act(self, obs: np.ndarray) -> np.ndarray:
        state = np.array(obs[:STATE_DIM], dtype=np.float64)
        if self.aim_tcp:
            state[POSITION_SLICES["goal"][0] + 2] += TCP_BELOW_HAND  # the goal's z
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            action = self._policy.get_action(state)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


register_expert("metaworld", MetaWorldExpert)
