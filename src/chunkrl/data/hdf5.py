"""HDF5 datasets in the robomimic layout.

data/                      attrs: env_args (JSON), total, chunkrl_version
  demo_0/                  attrs: num_samples, task, task_index, seed, success, length
    obs      (T, obs_dim)  float32
    actions  (T, act_dim)  float32
    rewards  (T,)          float32
    dones    (T,)          uint8
    executed_actions (T, act_dim) float32  only in demos collected with injected noise:
                           what the env ran; `actions` holds the expert's clean labels
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from chunkrl.core.errors import DatasetError
from chunkrl.data.episodes import Episode

FORMAT_VERSION = 1


def write_episodes(path: str | os.PathLike, episodes: list[Episode], env_args: dict[str, Any]):
    """Write episodes atomically: a temp file in the same folder, then rename."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_args"] = json.dumps(env_args)
            data.attrs["total"] = int(sum(e.length for e in episodes))
            data.attrs["chunkrl_version"] = FORMAT_VERSION
            for i, ep in enumerate(episodes):
                g = data.create_group(f"demo_{i}")
                g.create_dataset("obs", data=ep.obs.astype(np.float32), compression="gzip")
                g.create_dataset("actions", data=ep.actions.astype(np.float32))
                g.create_dataset("rewards", data=ep.rewards.astype(np.float32))
                g.create_dataset("dones", data=ep.dones.astype(np.uint8))
                if ep.executed_actions is not None:
                    g.create_dataset(
                        "executed_actions", data=ep.executed_actions.astype(np.float32)
                    )
                g.attrs.update(
                    num_samples=ep.length,
                    task=ep.task,
                    task_index=ep.task_index,
                    seed=ep.seed,
                    success=bool(ep.success),
                    length=ep.length,
                )
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _open(path: str | os.PathLike):
    import h5py

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} does not exist — create it with `chunkrl collect`")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"dataset {path} is not a readable HDF5 file ({e})") from None
    if "data" not in f:
        f.close()
        raise DatasetError(
            f"dataset {path} has no group data/ — was it written by `chunkrl collect`?"
        )
    return f


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The dataset's `env_args` plus counts, without loading the arrays. A folder is read as
    a LeRobot dataset (data/lerobot.py)."""
    if Path(path).is_dir():
        from chunkrl.data.lerobot import read_lerobot_meta  # it imports this module

        return read_lerobot_meta(path)
    with _open(path) as f:
        try:
            meta = json.loads(f["data"].attrs["env_args"])
        except (KeyError, json.JSONDecodeError):
            raise DatasetError(f"dataset {path}: data/ lacks a valid env_args attribute") from None
        meta["num_episodes"] = len([k for k in f["data"] if k.startswith("demo_")])
        return meta


def read_episodes(path: str | os.PathLike) -> tuple[list[Episode], dict[str, Any]]:
    """All episodes (in `demo_<i>` order) and the dataset's env_args. A folder is read as a
    LeRobot dataset (data/lerobot.py), so every command that takes --dataset takes either."""
    if Path(path).is_dir():
        from chunkrl.data.lerobot import read_lerobot  # it imports this module

        episodes, meta = read_lerobot(path)
    else:
        episodes, meta = _read_hdf5(path)
    _check_layout(path, episodes, meta)
    return episodes, meta


def _read_hdf5(path) -> tuple[list[Episode], dict[str, Any]]:
    meta = read_meta(path)
    episodes = []
    with _open(path) as f:
        data = f["data"]
        keys = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))
        if not keys:
            raise DatasetError(f"dataset {path} holds no demo_<i> groups")
        for k in keys:
            g = data[k]
            try:
                ep = Episode(
                    obs=g["obs"][()],
                    actions=g["actions"][()],
                    rewards=g["rewards"][()],
                    dones=g["dones"][()].astype(bool),
                    task=str(g.attrs["task"]),
                    task_index=int(g.attrs["task_index"]),
                    seed=int(g.attrs["seed"]),
                    success=bool(g.attrs["success"]),
                    executed_actions=(
                        g["executed_actions"][()] if "executed_actions" in g else None
                    ),
                )
            except (KeyError, OSError) as e:
                raise DatasetError(
                    f"dataset {path}: data/{k} is incomplete or corrupt ({e})"
                ) from None
            lengths = {len(ep.obs), len(ep.actions), len(ep.rewards), len(ep.dones)}
            if ep.executed_actions is not None:
                lengths.add(len(ep.executed_actions))
            if len(lengths) != 1:
                raise DatasetError(f"dataset {path}: data/{k} arrays differ in length")
            _check_finite(path, k, ep)
            episodes.append(ep)
    return episodes, meta


def _check_layout(path, episodes: list[Episode], meta: dict[str, Any]) -> None:
    """What training reads beyond the arrays: env_args naming the env and its task list,
    `(T, width)` arrays of one width across episodes, task indices inside that list."""
    if not isinstance(meta.get("env"), str) or not isinstance(meta.get("tasks"), list):
        raise DatasetError(f"dataset {path}: env_args must name the env and list its tasks")
    first = episodes[0]
    for i, ep in enumerate(episodes):
        for name in ("obs", "actions"):
            arr, ref = getattr(ep, name), getattr(first, name)
            if arr.ndim != 2 or arr.shape[1] != ref.shape[1]:
                raise DatasetError(
                    f"dataset {path}: episode {i}'s {name} has shape {arr.shape}; every "
                    f"episode's must be (steps, {ref.shape[1] if ref.ndim == 2 else 'width'})"
                )
        if not 0 <= ep.task_index < len(meta["tasks"]):
            raise DatasetError(
                f"dataset {path}: episode {i} has task_index {ep.task_index}, outside its "
                f"{len(meta['tasks'])} tasks"
            )


def check_suite_sizes(path, env: str, episode: Episode) -> None:
    """A dataset must hold its suite's observation and action sizes."""
    from chunkrl.envs import space_sizes  # here: data/ must not import the envs at import time

    want = space_sizes(env)
    for name, label in (("obs", "observations"), ("actions", "actions")):
        got = getattr(episode, name).shape[1]
        if got != want[name]:
            raise DatasetError(
                f"dataset {path}: {name} has {got} values a step, {env}'s {label} have {want[name]}"
            )


def _check_finite(path, key: str, ep: Episode) -> None:
    """A NaN or inf in a demo would poison the normaliser and every loss that sees it."""
    for name in ("obs", "actions", "rewards", "executed_actions"):
        arr = getattr(ep, name)
        if arr is None:
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            raise DatasetError(
                f"dataset {path}: {key} has non-finite values in {name} "
                f"(first at step {int(np.argwhere(bad)[0, 0])})"
            )
