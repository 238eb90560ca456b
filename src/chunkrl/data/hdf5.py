"""HDF5 datasets in the robomimic layout.

data/                      attrs: env_args (JSON), total, chunkrl_version
  demo_0/                  attrs: num_samples, task, task_index, seed, success, length
    obs/state (T, obs_dim) float32  (robomimic's obs/<key>; format 1 had one dataset `obs`)
    actions  (T, act_dim)  float32
    rewards  (T,)          float32
    dones    (T,)          uint8
    executed_actions (T, act_dim) float32  only in demos collected with injected noise:
                           what the env ran; `actions` holds the expert's clean labels
    next_obs/state (T, obs_dim) float32  the observation each action led to (obs/state one
                           step on, then the episode's last observation): robomimic's
                           next_obs; absent where the last one is not known

env_args holds robomimic's keys (env_name: the suite's gymnasium id, type 2: a gym env,
env_kwargs) beside chunkrl's (env: the suite, tasks: its task list). A robomimic file from
elsewhere (no `env` in env_args) is read for a suite named by the caller (`chunkrl export
--dataset FILE.h5 --env <suite> --format hdf5 --out demos.h5` converts it): its obs/<key>
datasets are concatenated in key order, a demo without chunkrl's attrs is a success of the
suite's only task (or of the task its `task` attr names) from an unknown seed, and mask/
filter keys are not applied (a warning says so).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from chunkrl.core.errors import ChunkRLError, ConfigError, DatasetError, EnvError
from chunkrl.core.io import fsync_parent, fsync_tree, remove_stale_temps, temp_beside
from chunkrl.core.validation import FLOAT32_MAX
from chunkrl.data.episodes import UNKNOWN_SEED, Episode

log = logging.getLogger(__name__)

FORMAT_VERSION = 2
OBS_KEY = "state"
ROBOMIMIC_GYM_TYPE = 2  # robomimic's EnvType.GYM_TYPE
_DEMO = re.compile(r"demo_(\d+)")
DEMO_MEMBERS = ("obs", "actions", "rewards", "dones", "executed_actions", "next_obs")


def write_episodes(path: str | os.PathLike, episodes: list[Episode], env_args: dict[str, Any]):
    """Write episodes atomically: a temp file in the same folder, then rename."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    tmp = temp_beside(path)
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["env_args"] = json.dumps(robomimic_env_args(env_args))
            data.attrs["total"] = int(sum(e.length for e in episodes))
            data.attrs["chunkrl_version"] = FORMAT_VERSION
            for i, ep in enumerate(episodes):
                _write_demo(data.create_group(f"demo_{i}"), ep)
        fsync_tree(tmp)
        os.replace(tmp, path)
        fsync_parent(path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_demo(g, ep: Episode) -> None:
    # fletcher32: h5py checks each chunk's checksum on reading, so a flipped bit is an error
    put = functools.partial(g.create_dataset, fletcher32=True)
    put(f"obs/{OBS_KEY}", data=ep.obs.astype(np.float32), compression="gzip")
    put("actions", data=ep.actions.astype(np.float32))
    put("rewards", data=ep.rewards.astype(np.float32))
    put("dones", data=ep.dones.astype(np.uint8))
    if ep.executed_actions is not None:
        put("executed_actions", data=ep.executed_actions.astype(np.float32))
    if ep.final_obs is not None:
        put(f"next_obs/{OBS_KEY}", data=ep.next_obs.astype(np.float32), compression="gzip")
    g.attrs.update(
        num_samples=ep.length,
        task=ep.task,
        task_index=ep.task_index,
        seed=ep.seed,
        success=bool(ep.success),
        length=ep.length,
    )


def robomimic_env_args(env_args: dict[str, Any]) -> dict[str, Any]:
    """chunkrl's env_args plus the keys robomimic reads, for the suite: its gymnasium id, no
    kwargs (a converted file keeps its own under source_env_args)."""
    from chunkrl.envs.registry import gym_id  # here: data/ must not import the envs at import

    out = {**env_args, "type": ROBOMIMIC_GYM_TYPE, "env_kwargs": {}}  # a suite takes none here
    if isinstance(out.get("env"), str):
        out["env_name"] = gym_id(out["env"])
    return out


def _open(path: str | os.PathLike):
    import h5py

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} does not exist — create it with `chunkrl collect`")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"dataset {path} is not a readable HDF5 file ({e})") from None
    if not isinstance(f.get("data"), h5py.Group):  # missing, or a dataset of that name
        f.close()
        raise DatasetError(
            f"dataset {path} has no group data/ — was it written by `chunkrl collect`?"
        )
    return f


def read_meta(path: str | os.PathLike, env: str | None = None) -> dict[str, Any]:
    """The dataset's `env_args` plus counts, without loading the arrays; `env`: the suite of
    a file chunkrl did not write (the module docstring). A folder is read as a LeRobot
    dataset (data/lerobot.py)."""
    if Path(path).is_dir():
        from chunkrl.data.lerobot import read_lerobot_meta  # it imports this module

        return read_lerobot_meta(path, env)
    with _open(path) as f:
        meta = _env_args(path, f["data"], env)
        meta["num_episodes"] = len(_demo_keys(path, f["data"], warn=False))
        return meta


def _env_args(path, data, env: str | None) -> dict[str, Any]:
    label, source = f"dataset {path}'s env_args", f"HDF5 dataset {Path(path).name}"
    if "env_args" not in data.attrs:  # a file from elsewhere that records no env at all
        return suite_env_args(path, None, env, f"dataset {path} (no env_args)", source)
    try:
        env_args = json.loads(data.attrs["env_args"])
    except (TypeError, ValueError):  # ValueError: bad JSON, bytes that are no text
        raise DatasetError(f"dataset {path}: data/ lacks a valid env_args attribute") from None
    if not isinstance(env_args, dict):
        raise DatasetError(f"dataset {path}: data/ env_args is not a JSON object")
    own = isinstance(env_args.get("env"), str)
    if own and not isinstance(env_args.get("tasks"), list):
        raise DatasetError(f"dataset {path}: env_args must name the env and list its tasks")
    out = suite_env_args(path, env_args if own else None, env, label, source)
    return out if own else {**out, "source_env_args": env_args}


def suite_env_args(dataset, written: dict | None, env: str | None, label: str, source: str):
    """The env_args chunkrl `written` into a dataset (`env`, if given, must be its env), or
    for a dataset from elsewhere (None) those of suite `env`, which it then needs."""
    if written is not None:
        if env is not None and env != written["env"]:
            raise ConfigError(f"env {env!r}: dataset {dataset} was collected on {written['env']}")
        return written
    if env is None:
        raise DatasetError(
            f"{label} names no chunkrl env (chunkrl did not write it): convert it with "
            f"`chunkrl export --dataset {dataset} --env <suite> --format hdf5 --out FILE.h5`"
        )
    from chunkrl.envs import get_suite  # the suite registry, for a dataset from elsewhere

    return {"env": env, "tasks": list(get_suite(env).tasks), "source": source}


def _demo_keys(path, data, warn: bool = True) -> list[str]:
    """`demo_<i>` groups in numeric order; other groups are not demos (warned about)."""
    keys = sorted((k for k in data if _DEMO.fullmatch(k)), key=lambda k: int(k[5:]))
    others = sorted(k for k in data if not _DEMO.fullmatch(k))
    if warn and others:
        log.warning("dataset %s: data/ groups %s are not demo_<i>; not read", path, others)
    return keys


def read_episodes(
    path: str | os.PathLike, env: str | None = None
) -> tuple[list[Episode], dict[str, Any]]:
    """All episodes (in `demo_<i>` order) and the dataset's env_args; `env`: the suite of a
    file chunkrl did not write. A folder is read as a LeRobot dataset (data/lerobot.py), so
    every command that takes --dataset takes either."""
    if Path(path).is_dir():
        from chunkrl.data.lerobot import read_lerobot  # it imports this module

        episodes, meta = read_lerobot(path, env)
    else:
        episodes, meta = _read_hdf5(path, env)
    _check_layout(path, episodes, meta)
    if "source" in meta and not Path(path).is_dir():  # from elsewhere: the suite's sizes
        check_suite_sizes(path, meta["env"], episodes[0])
    return episodes, meta


def _read_hdf5(path, env: str | None) -> tuple[list[Episode], dict[str, Any]]:
    try:
        return _read_hdf5_file(path, env)
    except ChunkRLError:  # the file's own errors, and a suite it was not collected on
        raise
    except (KeyError, OSError, RuntimeError, TypeError, ValueError) as e:
        # a damaged object header or link table (h5py raises these outside a demo's arrays)
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DatasetError(f"dataset {path} is corrupt ({reason})") from None


def _read_hdf5_file(path, env: str | None) -> tuple[list[Episode], dict[str, Any]]:
    with _open(path) as f:
        data = f["data"]
        meta = _env_args(path, data, env)
        meta["num_episodes"] = len(keys := _demo_keys(path, data))
        if not keys:
            raise DatasetError(f"dataset {path} holds no demo_<i> groups")
        if "mask" in f:
            log.warning("dataset %s: mask/ filter keys %s not applied", path, sorted(f["mask"]))
        episodes = [_read_demo(path, data[k], k, meta) for k in keys]
        unread = sorted({m for k in keys for m in data[k]} - set(DEMO_MEMBERS))
    if unread:  # robomimic's states, ...: not carried into what chunkrl writes
        log.warning("dataset %s: demo members %s are not read", path, unread)
    return episodes, meta


def _read_demo(path, g, key: str, meta: dict[str, Any]) -> Episode:
    import h5py

    if not isinstance(g, h5py.Group):
        raise DatasetError(f"dataset {path}: data/{key} is not a group")
    for name in ("actions", "rewards", "dones"):
        if name in g and not isinstance(g[name], h5py.Dataset):
            raise DatasetError(f"dataset {path}: data/{key}/{name} is not a dataset")
    try:
        arrays = {name: g[name][()] for name in ("actions", "rewards", "dones")}
        arrays["obs"] = _obs(path, g, key, foreign="source" in meta)
        if "executed_actions" in g:
            arrays["executed_actions"] = g["executed_actions"][()]
        if "next_obs" in g:
            arrays["next_obs"] = _obs(path, g, key, foreign="source" in meta, member="next_obs")
        attrs = _demo_attrs(path, g.attrs, key, meta)
    except DatasetError:
        raise
    except (KeyError, OSError, TypeError, ValueError) as e:
        raise DatasetError(f"dataset {path}: data/{key} is incomplete or corrupt ({e})") from None
    for name, arr in arrays.items():
        if not isinstance(arr, np.ndarray):  # a string (bytes) or h5py.Empty
            raise DatasetError(
                f"dataset {path}: data/{key} {name} is no array ({type(arr).__name__})"
            )
        if arr.ndim != (1 if name in ("rewards", "dones") else 2):
            raise DatasetError(f"dataset {path}: data/{key} {name} has shape {arr.shape}")
    lengths = {len(a) for a in arrays.values()}
    if len(lengths) != 1:
        steps = ", ".join(f"{name} {len(a)}" for name, a in arrays.items())
        raise DatasetError(f"dataset {path}: data/{key} arrays differ in steps ({steps})")
    if lengths == {0}:
        raise DatasetError(f"dataset {path}: data/{key} has no steps")
    told = g.attrs.get("num_samples")  # robomimic sizes a demo by it
    if told is not None and (not _is_int(told) or int(told) != len(arrays["actions"])):
        raise DatasetError(
            f"dataset {path}: data/{key} num_samples {_shown(told)} but "
            f"{len(arrays['actions'])} steps"
        )
    _check_finite(path, key, arrays)
    arrays["dones"] = arrays["dones"].astype(bool)
    if "next_obs" in arrays:
        next_obs, own = arrays.pop("next_obs"), "source" not in meta
        arrays["final_obs"] = _final_obs(path, key, next_obs, arrays["obs"], strict=own)
    return Episode(**arrays, **attrs)


def _final_obs(path, key: str, next_obs, obs, strict: bool) -> np.ndarray | None:
    """The episode's last observation from its next_obs, which in chunkrl's own files must be
    obs one step on; a file from elsewhere gives its last row where the shapes agree (else
    none: chunkrl writes next_obs again from obs)."""
    if not strict:
        return next_obs[-1] if next_obs.shape == obs.shape else None
    if next_obs.shape != obs.shape:
        raise DatasetError(
            f"dataset {path}: data/{key} next_obs has shape {next_obs.shape}, obs {obs.shape}"
        )
    if not np.array_equal(next_obs[:-1], obs[1:]):
        step = int(np.nonzero((next_obs[:-1] != obs[1:]).any(axis=1))[0][0])
        raise DatasetError(
            f"dataset {path}: data/{key} next_obs[{step}] is not obs[{step + 1}]: next_obs "
            "must be the observation each action led to"
        )
    return next_obs[-1]


def _obs(path, g, key: str, foreign: bool, member: str = "obs") -> np.ndarray:
    """A demo's observations (`member` "next_obs": those each action led to): the dataset
    `obs` (format 1), or robomimic's obs/<key> group: chunkrl's `state`, or every key of a
    file from elsewhere side by side in key order."""
    import h5py

    node = g[member]
    if isinstance(node, h5py.Dataset):
        return node[()]
    if not foreign:
        return node[OBS_KEY][()]
    names = sorted(node)
    if not names or not all(isinstance(node[n], h5py.Dataset) for n in names):
        raise DatasetError(
            f"dataset {path}: data/{key}/{member} must hold observation datasets only"
        )
    # robomimic's camera keys (agentview_image, ..._depth) hold (T, H, W, C) frames
    images = [n for n in names if node[n].ndim >= 4 or n.endswith(("image", "rgb", "depth"))]
    if images:
        raise DatasetError(
            f"dataset {path}: data/{key}/{member}/{images[0]} holds image frames "
            f"{node[images[0]].shape}; image observations are not supported yet (chunkrl "
            "reads low-dimensional obs/<key> datasets)"
        )
    parts = [node[n][()] for n in names]
    if any(p.ndim == 0 or len(p) != len(parts[0]) for p in parts):
        raise DatasetError(
            f"dataset {path}: data/{key}/{member} datasets {names} differ in steps "
            f"({[p.shape for p in parts]})"
        )
    return np.concatenate([p.reshape(len(p), -1) for p in parts], axis=1)


def _demo_attrs(path, attrs, key: str, meta: dict[str, Any]) -> dict[str, Any]:
    """task, task_index, seed and success; in a file from elsewhere ("source" in meta) the
    missing ones as the module docstring says."""
    tasks = meta["tasks"]
    if "source" not in meta:
        task, index = _text(attrs["task"]), _int(path, key, attrs, "task_index")
        seed, success = _int(path, key, attrs, "seed"), attrs["success"]
    else:
        if "task" in attrs:
            task = _text(attrs["task"])
        elif len(tasks) == 1:
            task = tasks[0]
        else:
            raise DatasetError(
                f"dataset {path}: data/{key} has no `task` attr and {meta['env']} has "
                f"{len(tasks)} tasks"
            )
        if task not in tasks:
            raise DatasetError(f"dataset {path}: data/{key} task {task!r} is not in {meta['env']}")
        index = tasks.index(task)
        seed = _int(path, key, attrs, "seed") if "seed" in attrs else UNKNOWN_SEED
        success = attrs.get("success", True)  # robomimic's demos are the successful ones
    if not (isinstance(success, (bool, np.bool_)) or _is_int(success) and success in (0, 1)):
        raise DatasetError(f"dataset {path}: data/{key} success {success!r} is not a boolean")
    return {"task": task, "task_index": index, "seed": seed, "success": bool(success)}


def _shown(value) -> str:
    """An attribute as the file holds it, without numpy's repr (np.int64(99))."""
    return str(value.item() if isinstance(value, np.generic) else value)


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _int(path, key: str, attrs, name: str) -> int:
    value = attrs[name]
    if not _is_int(value):
        raise DatasetError(f"dataset {path}: data/{key} {name} {value!r} is not an integer")
    return int(value)


def _text(value) -> str:
    """A string attr as h5py gives it: str, or bytes from other writers."""
    return value.decode() if isinstance(value, (bytes, np.bytes_)) else str(value)


def _check_layout(path, episodes: list[Episode], meta: dict[str, Any]) -> None:
    """What training reads beyond the arrays: env_args naming the env and its task list,
    `(T, width)` arrays of one width across episodes, task indices inside that list."""
    if not isinstance(meta.get("env"), str) or not isinstance(meta.get("tasks"), list):
        raise DatasetError(f"dataset {path}: env_args must name the env and list its tasks")
    first = episodes[0]
    for i, ep in enumerate(episodes):
        _check_shapes(path, i, ep, first)
        if not 0 <= ep.task_index < len(meta["tasks"]):
            raise DatasetError(
                f"dataset {path}: episode {i} has task_index {ep.task_index}, outside its "
                f"{len(meta['tasks'])} tasks"
            )
        if ep.task != meta["tasks"][ep.task_index]:  # demo filters read names, windows indices
            raise DatasetError(
                f"dataset {path}: episode {i} is of task {ep.task!r} but its task_index "
                f"{ep.task_index} is {meta['tasks'][ep.task_index]!r} in the dataset's task list"
            )


def _check_shapes(path, i: int, ep: Episode, first: Episode) -> None:
    """`(T, width)` obs and actions of one non-zero width across episodes, `(T,)` rewards and
    dones, executed actions shaped like the actions."""
    for name in ("obs", "actions"):
        arr, ref = getattr(ep, name), getattr(first, name)
        if arr.ndim != 2 or arr.shape[1] != ref.shape[1] or arr.shape[1] == 0:
            width = ref.shape[1] if ref.ndim == 2 and ref.shape[1] else "width > 0"
            raise DatasetError(
                f"dataset {path}: episode {i}'s {name} has shape {arr.shape}; every "
                f"episode's must be (steps, {width})"
            )
    for name in ("rewards", "dones"):
        arr = getattr(ep, name)
        if arr.shape != (len(ep.obs),):
            raise DatasetError(
                f"dataset {path}: episode {i}'s {name} has shape {arr.shape}, not "
                f"({len(ep.obs)},): one value a step"
            )
    final = ep.final_obs
    if final is not None and final.shape != (ep.obs.shape[1],):
        raise DatasetError(
            f"dataset {path}: episode {i}'s final observation has shape {final.shape}, its "
            f"observations {ep.obs.shape[1]} values a step"
        )
    exe = ep.executed_actions
    if exe is not None and exe.shape != ep.actions.shape:
        raise DatasetError(
            f"dataset {path}: episode {i}'s executed_actions have shape {exe.shape}, its "
            f"actions {ep.actions.shape}"
        )


def check_suite_sizes(path, env: str, episode: Episode) -> None:
    """A dataset must hold its suite's observation and action sizes."""
    from chunkrl.envs import space_sizes  # here: data/ must not import the envs at import time

    try:
        want = space_sizes(env)
    except EnvError as e:
        raise DatasetError(f"dataset {path}: env_args.env {env!r}: {e}") from None
    for name, label in (("obs", "observations"), ("actions", "actions")):
        got = getattr(episode, name).shape[1]
        if got != want[name]:
            raise DatasetError(
                f"dataset {path}: {name} has {got} values a step, {env}'s {label} have {want[name]}"
            )


def _check_finite(path, key: str, ep) -> None:
    """A NaN or inf in a demo would poison the normaliser and every loss that sees it; a
    non-numeric array is no demo. `ep`: an Episode or a dict of its arrays."""
    for name in ("obs", "actions", "rewards", "dones", "executed_actions", "next_obs"):
        arr = ep.get(name) if isinstance(ep, dict) else getattr(ep, name)
        if arr is None:
            continue
        real = np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
        if not (real or arr.dtype == bool):  # complex values would lose their imaginary part
            raise DatasetError(f"dataset {path}: {key} {name} has non-numeric dtype {arr.dtype}")
        # training runs in float32: a float64 value past its range would turn inf there
        for bad, what in (
            (~np.isfinite(arr), "non-finite values"),
            (np.abs(arr) > FLOAT32_MAX, "values beyond float32's range"),
        ):
            if bad.any():
                raise DatasetError(
                    f"dataset {path}: {key} has {what} in {name} "
                    f"(first at step {int(np.argwhere(bad)[0, 0])})"
                )
        if name == "dones" and arr.dtype != bool and not np.isin(arr, (0, 1)).all():
            raise DatasetError(f"dataset {path}: {key} dones must be 0 or 1 (true or false)")
