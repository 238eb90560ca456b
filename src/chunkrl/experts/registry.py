"""Scripted experts by suite family: `register_expert("metaworld", factory)` and
`make_expert("metaworld/mt10", "push-v3")`, so a new suite adds its expert in its own module."""

from __future__ import annotations

from collections.abc import Callable

from chunkrl.core.errors import EnvError

EXPERTS: dict[str, Callable] = {}
"""Suite family (the env name's prefix) -> `factory(task, fixes) -> expert with act(obs)`."""


def register_expert(family: str, factory: Callable) -> None:
    if family in EXPERTS and EXPERTS[family] is not factory:
        raise ValueError(f"an expert for suite family {family!r} is already registered")
    EXPERTS[family] = factory


def make_expert(env_name: str, task: str, fixes: bool = True):
    """The scripted expert for `task` of env `env_name` (`fixes`: correct the known flaws of
    shipped scripts, where the family knows some)."""
    family = env_name.partition("/")[0]
    if family not in EXPERTS:
        known = ", ".join(EXPERTS) or "none"
        raise EnvError(f"no scripted expert for env {env_name!r} (experts exist for: {known})")
    return EXPERTS[family](task, fixes)
