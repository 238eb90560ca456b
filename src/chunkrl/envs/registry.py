"""Env factories by name: `<family>/<rest>`, e.g. `metaworld/push-v3`, `metaworld/mt10`.

A name maps to a *suite*: an ordered list of tasks, the observation layout, and a
constructor for one task's env. Multi-task suites put a one-hot of the task index at the end
of the observation, so one policy can serve all tasks; single-task names do not. A suite
family registers itself with `register_suite` (see envs/metaworld.py); this module knows no
family by name. Reward shaping is a wrapper (envs/wrappers.py) that `make_env` adds.
"""

from __future__ import annotations

import copy
import functools
import operator
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from chunkrl.core.errors import ConfigError, EnvError
from chunkrl.core.plugins import plugin_hint
from chunkrl.envs.wrappers import ObsHistory, Perturbation, RewardShaping


@dataclass(frozen=True)
class Suite:
    """What a policy or an algorithm needs to know about a suite, without building an env.

    `obs_slices`: where named quantities sit in the observation (`[lo, hi)`).
    `obs_features`: the feature sets the suite offers a policy, by name; each is a JSON-ready
    spec (`policies/features.py` computes it, and the checkpoint stores it).
    """

    name: str
    tasks: tuple[str, ...]
    multitask: bool
    max_episode_steps: int
    obs_slices: dict[str, tuple[int, int]] = field(default_factory=dict)
    obs_features: dict[str, dict] = field(default_factory=dict)
    obs_groups: dict[str, tuple[int, int]] = field(default_factory=dict)
    """The observation's input groups for token-based policies (ACT: one token each), e.g.
    proprioception and objects; {}: `obs_slices` (or the whole observation)."""
    demo_max_steps: int = 0
    """Steps a scripted demo may take before `chunkrl collect` discards it (0: the episode
    limit)."""
    control_fps: int = 40
    """Control steps a second (MetaWorld 80, ALOHA 50, Push-T 10): evaluation videos play at
    this rate, real time."""
    graded: bool = False
    """Episodes are graded beyond success (`info["score"]`: Push-T's coverage); evaluation
    reports show the score even where it equals success."""
    reward_stages: int = 0
    """The highest stage of a staged reward (ALOHA: 4, reported per step as `info["stage"]`);
    0: the suite's reward has no stages (training then logs none)."""

    def feature_spec(self, name: str) -> dict:
        """A copy of feature set `name`'s spec ("" = no features: `{}`)."""
        if not name:
            return {}
        if name not in self.obs_features:
            valid = ", ".join(repr(n) for n in ["", *self.obs_features])
            raise ConfigError(
                f"obs_features: {self.name} has no feature set {name!r}; valid: {valid}"
            )
        return copy.deepcopy(self.obs_features[name])


@dataclass(frozen=True)
class SuiteFamily:
    """A registered family: `resolve(rest)` -> Suite (EnvError if unknown), `make(suite,
    task_index, **kwargs)` -> env (`task_index` None: the whole suite as one env), and
    `names()` -> every valid full name (for `chunkrl envs` and error messages)."""

    prefix: str
    resolve: Callable[[str], Suite]
    make: Callable[..., gym.Env]
    names: Callable[[], list[str]]


_FAMILIES: dict[str, SuiteFamily] = {}


def register_suite(
    prefix: str, *, make: Callable[..., gym.Env], names: Callable[[], list[str]]
) -> Callable[[Callable[[str], Suite]], Callable[[str], Suite]]:
    """Decorator for a family's resolver: names `<prefix>/<rest>` resolve through it."""

    def register(resolve: Callable[[str], Suite]) -> Callable[[str], Suite]:
        if prefix in _FAMILIES:
            raise EnvError(f"suite family {prefix!r} is registered twice")
        _FAMILIES[prefix] = SuiteFamily(prefix, resolve, make, names)
        register_gym_ids(names())
        return resolve

    return register


def valid_env_names() -> list[str]:
    return [n for family in _FAMILIES.values() for n in family.names()]


def unknown_env(name: str) -> EnvError:
    """One example per family (its first name), and where to find the rest."""
    names = valid_env_names()
    firsts = [family.names()[0] for family in _FAMILIES.values()]
    return EnvError(
        f"unknown env {name!r}; valid names: {', '.join(firsts)}, ... "
        f"({len(names)} in all: `chunkrl envs` lists them){plugin_hint()}"
    )


def _family(name: str) -> tuple[SuiteFamily, str]:
    if not isinstance(name, str):  # e.g. null in a hand-edited file
        raise EnvError(f"env {name!r} is not an env name (`chunkrl envs` lists them)")
    prefix, _, rest = name.partition("/")
    if prefix not in _FAMILIES or not rest:
        raise unknown_env(name)
    return _FAMILIES[prefix], rest


def get_suite(name: str) -> Suite:
    family, rest = _family(name)
    return family.resolve(rest)


def offscreen_gl_defaults() -> None:
    """Offscreen rendering on a headless CPU machine: Mesa's surfaceless EGL is what works
    here. Called by an env family before its renderer starts (MuJoCo and dm_control read
    these then), so importing chunkrl changes no process environment."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")


# make_env's reward keywords -> RewardShaping's arguments
_REWARD_KWARGS = {
    "reward_mode": "mode",
    "reward_scale": "scale",
    "success_bonus": "success_bonus",
}


def space_sizes(name: str) -> dict[str, int]:
    """`{"obs": observation width, "actions": action width}` of suite `name` (one env built
    and closed to ask)."""
    env = make_env(name)
    try:
        return {"obs": env.observation_space.shape[0], "actions": env.action_space.shape[0]}
    finally:
        env.close()


def make_env(name: str, task: str | int | None = None, **kwargs: Any) -> gym.Env:
    """Build an env by name.

    `make_env("metaworld/push-v3")` is one task (39-d obs); `make_env("metaworld/mt10")` is
    the suite as one env that picks a task at each reset (`options={"task": ...}`), and
    `make_env("metaworld/mt10", task="push-v3")` is that task alone with the suite's one-hot.
    `reward_mode` ("dense" | "sparse"), `reward_scale` and `success_bonus`
    wrap the env in `RewardShaping`; without them it pays the suite's own (dense) reward.
    `perturb=P` pushes the env's object every step (`Perturbation`); `obs_frames=n` stacks
    the last n observations (`ObsHistory`, for policies with an observation history).
    Other keyword arguments (`max_episode_steps`, `render_mode`, ...) go to the task env.
    """
    family, _ = _family(name)
    suite = get_suite(name)
    shaping = {_REWARD_KWARGS[k]: kwargs.pop(k) for k in list(kwargs) if k in _REWARD_KWARGS}
    perturb = float(kwargs.pop("perturb", 0.0))
    frames = int(kwargs.pop("obs_frames", 1))
    index = None
    if task is not None:
        try:  # an int, or one from numpy (a vector env's task_indices)
            index = operator.index(task)
        except TypeError:
            index = _task_index(suite, task)
        if not 0 <= index < len(suite.tasks):
            raise EnvError(f"task index {index} outside [0, {len(suite.tasks)}) for {name}")
    try:
        env = family.make(suite, index, **kwargs)
    except TypeError as e:  # an unknown keyword: say which env refused it
        if "keyword argument" not in str(e):  # a bug inside the env: its own traceback
            raise
        raise EnvError(f"make_env({name!r}): {e}") from None
    if perturb:
        env = Perturbation(env, perturb)
    if shaping:
        env = RewardShaping(env, **shaping)
    return ObsHistory(env, frames) if frames != 1 else env


GYM_NAMESPACE = "chunkrl"


def gym_id(name: str) -> str:
    """The gymnasium id of a suite: `metaworld/push-v3` -> `chunkrl/metaworld-push-v3`
    (gymnasium ids hold one `/`, after the namespace)."""
    return f"{GYM_NAMESPACE}/{name.replace('/', '-')}"


def register_gym_ids(names: list[str]) -> None:
    """Make suites reachable through `gymnasium.make(gym_id(name), **make_env_kwargs)`
    (`register_suite` calls it for each family). No TimeLimit from gymnasium: each suite
    enforces its own episode limit. gymnasium keeps a `max_episode_steps` given to its `make`
    for a TimeLimit of its own inside that limit, so it can shorten episodes, not lengthen
    them; `make_env(name, max_episode_steps=n)` sets the suite's own."""
    for name in names:
        if gym_id(name) not in gym.registry:
            gym.register(
                gym_id(name),
                entry_point="chunkrl.envs.registry:make_env",
                kwargs={"name": name},
                disable_env_checker=False,
            )


def _task_index(suite: Suite, task: str) -> int:
    if task not in suite.tasks:
        raise EnvError(f"task {task!r} not in {suite.name}; valid: {', '.join(suite.tasks)}")
    return suite.tasks.index(task)


def task_env_fns(
    name: str, tasks: list[str] | None = None, envs_per_task: int = 1, **kwargs: Any
) -> list[Callable[[], gym.Env]]:
    """Picklable factories, `envs_per_task` per task, grouped task by task."""
    suite = get_suite(name)
    tasks = list(suite.tasks) if tasks is None else tasks
    return [
        functools.partial(make_env, name, task=t, **kwargs)
        for t in tasks
        for _ in range(envs_per_task)
    ]
