"""Env factories by name: `metaworld/<task>`, `metaworld/mt10`, `metaworld/mt50`.

A name maps to a *suite*: an ordered list of tasks and a constructor for one task's env.
Multi-task suites put a one-hot of the task index in the observation, so one policy can
serve all tasks; single-task names do not. New suites (ALOHA, Push-T) register here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from chunkrl.core.errors import EnvError


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[str, ...]
    multitask: bool
    max_episode_steps: int


def _metaworld_suite(rest: str) -> Suite:
    from chunkrl.envs import metaworld as mw

    if rest == "mt10":
        return Suite("metaworld/mt10", mw.MT10_TASKS, True, mw.MAX_EPISODE_STEPS)
    if rest == "mt50":
        return Suite("metaworld/mt50", mw.mt50_tasks(), True, mw.MAX_EPISODE_STEPS)
    if rest in mw.all_tasks():
        return Suite(f"metaworld/{rest}", (rest,), False, mw.MAX_EPISODE_STEPS)
    raise EnvError(_unknown(f"metaworld/{rest}"))


def valid_env_names() -> list[str]:
    from chunkrl.envs import metaworld as mw

    return ["metaworld/mt10", "metaworld/mt50"] + [f"metaworld/{t}" for t in mw.all_tasks()]


def _unknown(name: str) -> str:
    names = valid_env_names()
    return f"unknown env {name!r}; valid names: {', '.join(names[:3])}, ... ({len(names)} in all: `chunkrl envs` lists them)"


def get_suite(name: str) -> Suite:
    family, _, rest = name.partition("/")
    if family == "metaworld" and rest:
        return _metaworld_suite(rest)
    raise EnvError(_unknown(name))


def make_env(name: str, task: str | int | None = None, **kwargs: Any) -> gym.Env:
    """Build an env by name.

    `make_env("metaworld/push-v3")` is one task (39-d obs); `make_env("metaworld/mt10")` is
    the suite as one env that picks a task at each reset (`options={"task": ...}`), and
    `make_env("metaworld/mt10", task="push-v3")` is that task alone with the suite's one-hot.
    Extra keyword arguments (`max_episode_steps`, `render_mode`, ...) go to the task env.
    """
    from chunkrl.envs.metaworld import MetaWorldEnv, MultiTaskEnv

    suite = get_suite(name)
    if task is None:
        if not suite.multitask:
            return MetaWorldEnv(suite.tasks[0], **kwargs)
        return MultiTaskEnv(suite.tasks, **kwargs)
    index = task if isinstance(task, int) else _task_index(suite, task)
    if not 0 <= index < len(suite.tasks):
        raise EnvError(f"task index {index} outside [0, {len(suite.tasks)}) for {name}")
    num_tasks = len(suite.tasks) if suite.multitask else 0
    return MetaWorldEnv(suite.tasks[index], task_index=index, num_tasks=num_tasks, **kwargs)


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
