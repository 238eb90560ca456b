"""Push-T (gym-pusht 0.1.8) with state observations and diffusion_policy's score.

Suite `pusht/pusht`: one task, 300-step episodes, 10 Hz control. Observation (22-d):
agent position (0:2), block position (2:4), block angle as cos, sin (4:6; the raw angle jumps
at 2 pi), and the 8 corners of the block's T polygon (6:22; diffusion_policy's low-dim Push-T
samples 9 keypoints instead).
Positions are pixels of the 512 x 512 arena. Action: the agent's target position, clipped to
[0, 512]^2 (a PD controller moves the agent there).

`info["coverage"]` is the block's overlap with the goal; `info["score"]` is
`min(coverage / 0.95, 1)` (the per-step reward too) and an episode's score is its maximum
over time — diffusion_policy's Push-T metric. `info["success"]` (coverage > 0.95) ends the
episode. `perturb(p)` moves the block by `(p, p)` pixels, the push perturbation of
Bidirectional Decoding's Push-T (envs/wrappers.py `Perturbation` calls it every step).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.core.seeding import episode_seed
from chunkrl.envs.registry import Suite, register_suite, unknown_env

MAX_EPISODE_STEPS = 300
OBS_DIM = 22
OBS_SLICES = {"agent": (0, 2), "block_pos": (2, 4), "block_rot": (4, 6), "keypoints": (6, 22)}
OBS_GROUPS = {"agent": (0, 2), "block": (2, 22)}
SUCCESS_COVERAGE = 0.95
ARENA = 512.0


def block_pose(obs: np.ndarray) -> tuple[np.ndarray, float]:
    """The block's position and angle from an observation."""
    return obs[2:4].astype(np.float64), float(np.arctan2(obs[5], obs[4]))


class PushTEnv(gym.Env):
    """gym-pusht's Push-T with chunkrl's observation, seeding and info keys.

    `reset(seed=s)` (or `options={"goal_seed": s}`) draws the start the way gym-pusht does
    for seed `s`; `options={"state": [ax, ay, bx, by, angle]}` starts from a given state.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
        width: int = 224,
        height: int = 224,
    ):
        from gym_pusht.envs.pusht import PushTEnv as _GymPushT

        self.sim = _GymPushT(
            obs_type="state",
            render_mode="rgb_array",
            visualization_width=width,
            visualization_height=height,
        )
        self.task, self.task_index = "pusht", 0
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        self.action_space = gym.spaces.Box(0.0, ARENA, (2,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.goal_seed: int | None = None
        self._steps = 0

    def _obs(self) -> np.ndarray:
        s = self.sim
        obs = np.empty(OBS_DIM, np.float32)
        obs[0:2] = tuple(s.agent.position)
        obs[2:4] = tuple(s.block.position)
        obs[4:6] = np.cos(s.block.angle), np.sin(s.block.angle)
        obs[6:22] = s.get_keypoints(s._block_shapes).reshape(-1)
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        state = options.get("state")
        if state is not None:
            self.goal_seed = None  # a state, not a seed, starts it
            self.sim.reset(options={"reset_to_state": np.asarray(state, np.float64)})
        else:
            self.goal_seed = episode_seed(seed, options, self.np_random)
            self.sim.reset(seed=self.goal_seed)
        # a demo start: a demo's first actions on its seed; the episode begins where they end
        prefix = options.get("replay_actions")
        prefix = np.zeros((0, 2)) if prefix is None else np.asarray(prefix, np.float64)
        for a in prefix:
            self.sim.step(np.clip(a, 0.0, ARENA))
        self._steps = 0
        info = {"task": self.task, "task_index": 0, "goal_seed": self.goal_seed}
        return self._obs(), {**info, "replayed_steps": len(prefix)}

    def step(self, action):
        a = np.asarray(action, np.float64)
        if a.shape != (2,):
            raise EnvError(f"Push-T action must have shape (2,), got {a.shape}")
        _, _, _, _, sim_info = self.sim.step(np.clip(a, 0.0, ARENA))
        self._steps += 1
        coverage = float(sim_info["coverage"])
        score = min(coverage / SUCCESS_COVERAGE, 1.0)
        success = coverage > SUCCESS_COVERAGE
        truncated = (not success) and self._steps >= self.max_episode_steps
        info = {"success": success, "coverage": coverage, "score": score, "task": self.task}
        info["task_index"], info["is_success"] = 0, success  # SB3's name for success
        return self._obs(), score, success, truncated, info

    def perturb(self, p: float) -> None:
        """Move the block by `(p, p)` pixels (a push from outside; BID's Push-T)."""
        x, y = self.sim.block.position
        self.sim.block.position = (x + p, y + p)

    def render(self):
        return self.sim.render()

    def close(self):
        self.sim.close()


def _make(suite: Suite, task_index: int | None, **kwargs: Any) -> gym.Env:
    return PushTEnv(**kwargs)


@register_suite("pusht", make=_make, names=lambda: ["pusht/pusht"])
def pusht_suite(rest: str) -> Suite:
    if rest != "pusht":
        raise unknown_env(f"pusht/{rest}")
    return Suite(
        "pusht/pusht",
        ("pusht",),
        False,
        MAX_EPISODE_STEPS,
        obs_slices=dict(OBS_SLICES),
        obs_groups=dict(OBS_GROUPS),
        control_fps=10,
        graded=True,
    )
