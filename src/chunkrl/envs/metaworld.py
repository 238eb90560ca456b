"""MetaWorld v3 tasks as gymnasium envs with seeded goals and an optional task one-hot.

MetaWorld's own `reset(seed=...)` varies nothing in v3: goals only change through
`set_task`. We instead give every reset a *goal seed* and let the env draw its random reset
vector from a generator seeded with it (with MetaWorld's own rejection rules), so any integer
is a valid, reproducible goal and evaluation seeds can be kept disjoint from demo seeds.
"""

from __future__ import annotations

import os
import warnings
import zlib
from typing import Any

import gymnasium as gym
import numpy as np

# Offscreen rendering on a headless CPU machine: Mesa's surfaceless EGL is what works here.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

from chunkrl.core.errors import EnvError  # noqa: E402
from chunkrl.core.seeding import EVAL_SEED_BASE  # noqa: E402

STATE_DIM = 39
# where the positions sit in the 39-d state (the previous frame's copy follows at 18:36)
POSITION_SLICES = {"hand": (0, 3), "object": (4, 7), "object2": (11, 14), "goal": (36, 39)}
ACTION_DIM = 4
MAX_EPISODE_STEPS = 500

MT10_TASKS = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)


def all_tasks() -> tuple[str, ...]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(ALL_V3_ENVIRONMENTS.keys())


def mt50_tasks() -> tuple[str, ...]:
    return all_tasks()


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task with an observable goal.

    Observation: the 39-d MetaWorld state, followed by a one-hot of `task_index` over
    `num_tasks` when `num_tasks > 0` (multi-task suites). Action: 4-d in [-1, 1], clipped.
    `info["success"]` is MetaWorld's success flag; `reward_mode="sparse"` gives reward 1 on
    the success step and 0 otherwise (MetaWorld's shaped reward stays in `info`); rewards are
    multiplied by `reward_scale`, and `success_bonus` is added on the step that terminates the
    episode by success (dense reward + a bonus of `r_max / (1 - gamma)` makes ending the
    episode as good as staying at the goal forever, so the agent is not paid to dawdle); with `terminate_on_success` the episode
    terminates at the first success (episode length = steps to success, as in the papers).
    `reward_mode="progress"` pays the change in MetaWorld's shaped reward instead of its level:
    `γ·d_t − d_{t−1}` with `d_t` the shaped reward of step t (`d_{−1} = d_0`) and `γ =
    shaping_gamma` — potential-based shaping (Ng et al. 1999) with the shaped reward as the
    potential, so it telescopes to `γ^T·d_T − d_0` over an episode: the agent is paid for
    getting closer, not for time spent close, and only the discounted bonus decides the pace.
    `step_penalty` is subtracted from every step's reward (after scaling): an explicit price on
    time. With the dense reward and the bonus above, a step of delay near the goal costs almost
    nothing (`r_max` earned against `(1 - γ)·bonus` lost), so the pace is left to chance.
    (MetaWorld's shaped rewards are functions of the state reached, up to the gripper terms
    of a few tasks, so the potential is approximate there.)
    The goal of an episode is fixed by `reset(seed=s)` (or `options={"goal_seed": s}`);
    a reset without either draws the next goal seed from the env's own generator.
    `options={"replay_actions": a}` then steps the actions `a` (a demo's first actions on its
    own goal seed) before the episode begins: a start from a demo state, without state restore.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        task_index: int = 0,
        num_tasks: int = 0,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
        reward_mode: str = "dense",
        reward_scale: float = 1.0,
        success_bonus: float = 0.0,
        shaping_gamma: float = 0.99,
        step_penalty: float = 0.0,
        render_mode: str | None = None,
        width: int = 224,
        height: int = 224,
        camera_name: str = "corner",
    ):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS, MT50_V3_ARGS_KWARGS

        if task not in ALL_V3_ENVIRONMENTS:
            raise EnvError(
                f"unknown MetaWorld task {task!r}; valid: {', '.join(ALL_V3_ENVIRONMENTS)}"
            )
        if num_tasks and not 0 <= task_index < num_tasks:
            raise EnvError(f"task_index {task_index} outside [0, {num_tasks})")
        self.task = task
        self.task_index = task_index
        self.num_tasks = num_tasks
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = terminate_on_success
        if reward_mode not in ("dense", "sparse", "progress"):
            raise EnvError(
                f"reward_mode must be 'dense', 'sparse' or 'progress', got {reward_mode!r}"
            )
        if not 0 < shaping_gamma <= 1:
            raise EnvError(f"shaping_gamma must be in (0, 1], got {shaping_gamma}")
        if not step_penalty >= 0:
            raise EnvError(f"step_penalty must be >= 0, got {step_penalty}")
        self.step_penalty = float(step_penalty)
        self.reward_mode = reward_mode
        self.shaping_gamma = float(shaping_gamma)
        self._last_dense: float | None = None  # d_{t-1} for the progress reward
        self.reward_scale = float(reward_scale)
        self.success_bonus = float(success_bonus)
        self.render_mode = render_mode
        kwargs: dict[str, Any] = {}
        if render_mode is not None:
            kwargs = dict(
                render_mode=render_mode, width=width, height=height, camera_name=camera_name
            )
        self._env = ALL_V3_ENVIRONMENTS[task](**kwargs)
        inner = dict(MT50_V3_ARGS_KWARGS[task]["kwargs"])
        inner.pop("task_id", None)
        self._env._set_task_called = True
        self._env._partially_observable = False  # goal visible in obs[36:39], as in MT10
        # The obs space (used to clip observations) is cached with the goal hidden: recompute.
        self._env.__dict__.pop("sawyer_observation_space", None)
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env._set_task_inner(**inner)
        self._env.max_path_length = max(self.max_episode_steps, 1)

        obs_dim = STATE_DIM + num_tasks
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._onehot = np.zeros(num_tasks, np.float32)
        if num_tasks:
            self._onehot[task_index] = 1.0
        self._steps = 0
        # Goals depend on (seed, task name), not on the suite: push-v3 seed 7 is one goal.
        self._task_key = zlib.crc32(task.encode())
        self.goal_seed: int | None = None
        self.last_state: np.ndarray | None = None

    def _obs(self, state: np.ndarray) -> np.ndarray:
        self.last_state = state
        return np.concatenate([state.astype(np.float32), self._onehot])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "goal_seed" in options:
            goal_seed = int(options["goal_seed"])
        elif seed is not None:
            goal_seed = int(seed)
        else:
            goal_seed = int(self.np_random.integers(EVAL_SEED_BASE))
        self.goal_seed = goal_seed
        # The env samples (with rejection) its reset vector from this generator.
        self._env.np_random = np.random.Generator(np.random.PCG64([goal_seed, self._task_key]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state, _ = self._env.reset()
            # a demo start: replay a demo's first actions on its goal; the episode (its
            # length, limit and rewards) begins where they end
            prefix = options.get("replay_actions")
            prefix = np.zeros((0, ACTION_DIM)) if prefix is None else np.asarray(prefix, np.float32)
            # MetaWorld's own step limit counts the replayed actions too
            self._env.max_path_length = max(self.max_episode_steps, 1) + len(prefix)
            for a in prefix:
                state, *_ = self._env.step(np.clip(a, -1.0, 1.0))
        self._steps = 0
        self._last_dense = None
        info = {"task": self.task, "task_index": self.task_index, "goal_seed": goal_seed}
        return self._obs(state), info

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state, reward, _, _, info = self._env.step(action)
        self._steps += 1
        success = bool(info.get("success", 0.0))
        terminated = success and self.terminate_on_success
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        out = {
            "success": success,
            "task": self.task,
            "task_index": self.task_index,
            "dense_reward": float(reward),
        }
        if self.reward_mode == "sparse":
            reward = float(success)
        elif self.reward_mode == "progress":
            dense = float(reward)
            last = dense if self._last_dense is None else self._last_dense
            reward = self.shaping_gamma * dense - last
            self._last_dense = dense
        reward = reward * self.reward_scale - self.step_penalty
        if terminated:
            reward += self.success_bonus
        return self._obs(state), float(reward), terminated, truncated, out

    def render(self):
        # MuJoCo's offscreen buffer is bottom-up; MetaWorld returns it unflipped.
        frame = self._env.render()
        return None if frame is None else np.ascontiguousarray(frame[::-1])

    def close(self):
        self._env.close()


class MultiTaskEnv(gym.Env):
    """A suite of tasks as one env: each reset picks a task (`options["task"]`, else uniform)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, tasks: tuple[str, ...], **kwargs):
        self.tasks = tuple(tasks)
        self._kwargs = kwargs
        self._envs: dict[int, MetaWorldEnv] = {}
        first = self._get(0)
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.render_mode = kwargs.get("render_mode")
        self.current: MetaWorldEnv = first

    def _get(self, i: int) -> MetaWorldEnv:
        if i not in self._envs:
            self._envs[i] = MetaWorldEnv(
                self.tasks[i], task_index=i, num_tasks=len(self.tasks), **self._kwargs
            )
        return self._envs[i]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        task = options.pop("task", None)
        if task is None:
            i = int(self.np_random.integers(len(self.tasks)))
        elif isinstance(task, str):
            if task not in self.tasks:
                raise EnvError(f"task {task!r} not in suite; valid: {', '.join(self.tasks)}")
            i = self.tasks.index(task)
        else:
            i = int(task)
        if seed is None and "goal_seed" not in options:
            options["goal_seed"] = int(self.np_random.integers(EVAL_SEED_BASE))
        self.current = self._get(i)
        return self.current.reset(seed=seed, options=options)

    def step(self, action):
        return self.current.step(action)

    def render(self):
        return self.current.render()

    def close(self):
        for env in self._envs.values():
            env.close()
