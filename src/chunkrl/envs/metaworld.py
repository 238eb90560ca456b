"""MetaWorld v3 tasks as gymnasium envs with seeded goals and an optional task one-hot.

MetaWorld's own `reset(seed=...)` varies nothing in v3: goals only change through
`set_task`. We instead give every reset a *goal seed* and let the env draw its random reset
vector from a generator seeded with it (with MetaWorld's own rejection rules), so any integer
is a valid, reproducible goal and evaluation seeds can be kept disjoint from demo seeds.
The suite family "metaworld" (`metaworld/<task>`, `metaworld/mt10`, `metaworld/mt50`)
registers itself at the end of this module.
"""

from __future__ import annotations

import warnings
import zlib
from typing import Any

import gymnasium as gym
import numpy as np

from chunkrl.core.errors import EnvError
from chunkrl.core.seeding import EVAL_SEED_BASE, episode_seed
from chunkrl.envs.metaworld_speed import speed_up
from chunkrl.envs.registry import Suite, offscreen_gl_defaults, register_suite, unknown_env

STATE_DIM = 39
# where the positions sit in the 39-d state (the previous frame's copy follows at 18:36)
POSITION_SLICES = {"hand": (0, 3), "object": (4, 7), "object2": (11, 14), "goal": (36, 39)}
# the whole observation in groups (an ACT's tokens): hand and gripper, both objects' poses,
# the previous frame's hand and objects, the goal; a multi-task suite adds its task one-hot
OBS_GROUPS = {"hand": (0, 4), "objects": (4, 18), "previous": (18, 36), "goal": (36, 39)}
ACTION_DIM = 4
MAX_EPISODE_STEPS = 500

RELATIVE_FEATURES = {
    "positions": {k: list(v) for k, v in POSITION_SLICES.items()},
    "pairs": [["object", "hand"], ["object2", "hand"], ["goal", "object"], ["goal", "hand"]],
    "scale": 0.1,
}
"""`metaworld_relative`: hand->object, hand->second object, object->goal and hand->goal in
units of 10 cm. MetaWorld's scripted experts act on exactly these differences (move toward
`object - hand`, switch phase when it is small); a small MLP given only absolute positions
must learn each subtraction from few demos (see policies/features.py)."""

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


def _fast_visuals(model) -> None:
    """Switch off what makes a frame slow on software GL (Mesa): MetaWorld's 4096x4096 shadow
    map, 4x multisampling and reflective materials. A 224x224 frame of reach-v3 took 76-116
    ms with them and 10-14 ms without (50 frames, 2 shared CPU cores, Mesa EGL). These are
    visual fields only; the physics never reads them."""
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task with an observable goal.

    Observation: the 39-d MetaWorld state, followed by a one-hot of `task_index` over
    `num_tasks` when `num_tasks > 0` (multi-task suites). Action: 4-d in [-1, 1], clipped.
    Reward: MetaWorld's shaped (dense) reward as MetaWorld returns it (a Python float, or a
    NumPy float on some steps of a few tasks), also in `info["dense_reward"]` as a float;
    reshape it with `envs.wrappers.RewardShaping`. `info["success"]` is MetaWorld's success
    flag, and the episode terminates at the first success (episode length = steps to
    success, as in the papers); `terminate_on_success=False` runs on to the step limit (for
    diagnostics and throughput benchmarks that look past success).
    The goal of an episode is fixed by `reset(seed=s)` (or `options={"goal_seed": s}`);
    a reset without either draws the next goal seed from the env's own generator.
    `options={"replay_actions": a}` then steps the actions `a` (a demo's first actions on its
    own goal seed) before the episode begins: a start from a demo state, without state restore.
    With `render_mode="rgb_array"` frames are rendered without shadows, reflections or
    anti-aliasing (see `_fast_visuals`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        task_index: int = 0,
        num_tasks: int = 0,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        terminate_on_success: bool = True,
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
        self._pushable: bool | None = None  # `perturb`: whether the object moves as asked
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        kwargs: dict[str, Any] = {}
        if render_mode is not None:
            offscreen_gl_defaults()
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
        speed_up(self._env)  # the same bits; over MT50 a step 1.65x, a reset 1.95x as fast
        if render_mode is not None:
            _fast_visuals(self._env.model)  # before the first render creates the GL context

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
        goal_seed = self.goal_seed = episode_seed(seed, options, self.np_random)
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
        info = {"task": self.task, "task_index": self.task_index, "goal_seed": goal_seed}
        info["replayed_steps"] = len(prefix)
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
            "is_success": success,  # SB3's name (Monitor, EvalCallback)
            "task": self.task,
            "task_index": self.task_index,
            "dense_reward": float(reward),
        }
        # MetaWorld's reward object as it comes (a float32 on some steps of a few tasks):
        # RewardShaping's arithmetic then runs in the precision it always did
        return self._obs(state), reward, terminated, truncated, out

    def perturb(self, p: float) -> None:
        """Move the task's object by `(p, p)` millimetres in x, y (envs/wrappers.py
        `Perturbation`). Only a task whose object is a free body that MetaWorld's
        `_set_obj_xyz` places where `_get_pos_objects` reads it can be pushed: the first push
        checks that it moved by exactly that, and the others refuse (a button's joint, a
        site beside the body, or qpos that are the arm's). The object keeps its velocity, as
        BID's push on Push-T does (`_set_obj_xyz` zeroes it: a push of nothing would stop a
        carried or sliding object every step)."""
        env = self._env
        if not hasattr(env, "_set_obj_xyz"):
            raise EnvError(f"MetaWorld {self.task} cannot move its object: no perturbation")
        pos = np.array(env._get_pos_objects()[:3], np.float64)
        target = pos.copy()
        target[:2] += p / 1000.0
        qvel = env.data.qvel.copy()
        if self._pushable is None:
            qpos = env.data.qpos.copy()
            try:
                env._set_obj_xyz(target)
                moved = np.array(env._get_pos_objects()[:3], np.float64)
                self._pushable = bool(np.allclose(moved, target, atol=1e-6))
            except ValueError:  # its object is on a joint (a button, a drawer)
                self._pushable = False
            if self._pushable:  # placed: a second placing would change MuJoCo's warm start
                env.data.qvel[:] = qvel
                return
            env.set_state(qpos, qvel)
        if not self._pushable:
            raise EnvError(
                f"MetaWorld {self.task}: its object is not a free body placed where it is "
                "observed: --perturb cannot move it"
            )
        env._set_obj_xyz(target)
        env.data.qvel[:] = qvel  # the next physics step reads it; nothing derived is stale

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


def _metaworld_names() -> list[str]:
    return ["metaworld/mt10", "metaworld/mt50"] + [f"metaworld/{t}" for t in all_tasks()]


def _make(suite: Suite, task_index: int | None, **kwargs: Any) -> gym.Env:
    if task_index is None:
        if suite.multitask:
            return MultiTaskEnv(suite.tasks, **kwargs)
        return MetaWorldEnv(suite.tasks[0], **kwargs)
    num_tasks = len(suite.tasks) if suite.multitask else 0
    return MetaWorldEnv(
        suite.tasks[task_index], task_index=task_index, num_tasks=num_tasks, **kwargs
    )


@register_suite("metaworld", make=_make, names=_metaworld_names)
def metaworld_suite(rest: str) -> Suite:
    """`mt10`, `mt50` (multi-task, with a one-hot) or one task name such as `push-v3`."""
    if rest in ("mt10", "mt50"):
        tasks, multitask = (MT10_TASKS if rest == "mt10" else mt50_tasks()), True
    elif rest in all_tasks():
        tasks, multitask = (rest,), False
    else:
        raise unknown_env(f"metaworld/{rest}")
    return Suite(
        f"metaworld/{rest}",
        tasks,
        multitask,
        MAX_EPISODE_STEPS,
        obs_slices=dict(POSITION_SLICES),
        obs_groups={**OBS_GROUPS, **({"task": (39, 39 + len(tasks))} if multitask else {})},
        obs_features={"metaworld_relative": RELATIVE_FEATURES},
        demo_max_steps=200,  # the scripts succeed well within it; a slower attempt is dropped
        control_fps=80,
    )
