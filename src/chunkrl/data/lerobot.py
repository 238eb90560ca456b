"""LeRobot datasets in the on-disk format LeRobot 0.4.4 reads (codebase v3.0), state only.

DIR/meta/info.json      codebase_version, fps, features (dtype, shape, names); `chunkrl`: the
                        env_args and format version of the HDF5 dataset, so it converts back
                        exactly
DIR/meta/stats.json     min, max, mean, std, count, q01 ... q99 of each feature over all frames
DIR/meta/tasks.parquet  one row per task: its name (the pandas index) and task_index
DIR/meta/episodes/chunk-000/file-000.parquet
                        one row per episode: episode_index, tasks, length, where its frames are
                        (data/chunk_index, data/file_index, dataset_from_index,
                        dataset_to_index), its stats (stats/<feature>/<stat>), and chunkrl's
                        episode attrs: chunkrl/task_index (the suite's), chunkrl/seed,
                        chunkrl/success, chunkrl/executed_actions (whether the episode's
                        executed_action column is its own or a copy of action), and
                        chunkrl/final_observation (the observation after the last action,
                        where known: the HDF5 file's next_obs; LeRobot has no place for it)
DIR/data/chunk-000/file-000.parquet  (a new file past 100 MB)
                        one row per frame: observation.state (obs), action (actions),
                        next.reward (rewards), next.done (dones), executed_action (only when a
                        demo has them), timestamp, frame_index, episode_index, index, task_index

Frame t holds the observation action t was taken in, that action, and the reward and done
that followed it: LeRobot's `next.*` convention and chunkrl's `Episode`. `chunkrl export`
converts either way; `read_episodes` reads such a folder as it reads an .h5 file.

A state-only v3.0 dataset written by LeRobot itself (or anything else) names no chunkrl env:
`chunkrl export --dataset DIR --env <suite> --format hdf5 --out demos.h5` converts it, checking
its state and action sizes against the suite's. What it lacks is filled in: rewards 0 and done
at each episode's last frame without next.reward / next.done; success from next.success, else
true (demonstrations); env seeds unknown (-1: demo starts refuse them); task names mapped to
the suite's tasks (all to the one task of a one-task suite).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from chunkrl.core.errors import ConfigError, DatasetError
from chunkrl.core.io import fsync_parent, fsync_tree, remove_stale_temps, temp_beside
from chunkrl.core.validation import as_paths, check_output_file, check_output_folder
from chunkrl.data.episodes import UNKNOWN_SEED, Episode
from chunkrl.data.hdf5 import (
    FORMAT_VERSION,
    _check_finite,
    read_episodes,
    suite_env_args,
    write_episodes,
)

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# LeRobot's defaults: files per chunk folder, and the sizes past which it starts a new file
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
# control rate per suite family (envs/*.py: MetaWorld 5 substeps of 2.5 ms, ALOHA DT = 0.02 s,
# Push-T 10 Hz) and the robot LeRobot's robot_type names
SUITE_FPS = {"metaworld": 80, "aloha": 50, "pusht": 10}
ROBOT_TYPES = {"metaworld": "sawyer", "aloha": "aloha"}
# an env no suite family claims: LeRobot needs an integer rate; only timestamps depend on it
DEFAULT_FPS = 10

STATE, ACTION, EXECUTED = "observation.state", "action", "executed_action"
REWARD, DONE, SUCCESS = "next.reward", "next.done", "next.success"
FRAME_COLUMNS = (STATE, ACTION, REWARD, DONE, "index", "episode_index", "task_index")
REQUIRED_FRAME_COLUMNS = (STATE, ACTION, "index", "episode_index", "task_index")
LEROBOT_EPISODE_COLUMNS = (
    "episode_index",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)
CHUNKRL_EPISODE_COLUMNS = (
    "chunkrl/task_index",
    "chunkrl/seed",
    "chunkrl/success",
    "chunkrl/executed_actions",
)
FINAL_OBS = "chunkrl/final_observation"  # optional: absent, or null for an episode without
KNOWN_FEATURES = {*FRAME_COLUMNS, EXECUTED, SUCCESS, "timestamp", "frame_index"}


# --- writing ---------------------------------------------------------------------------------
def write_lerobot(
    path: str | os.PathLike,
    episodes: list[Episode],
    env_args: dict[str, Any],
    fps: int | None = None,
) -> Path:
    """Write `episodes` as a LeRobot dataset folder, atomically: a temp folder beside `path`,
    then renamed over it. `fps` (default: the suite's control rate) sets the timestamps."""
    path = Path(path)
    if not episodes:
        raise DatasetError(f"no episodes to write to {path}")
    family = str(env_args.get("env", "")).partition("/")[0]
    fps = fps or SUITE_FPS.get(family, DEFAULT_FPS)
    tasks = sorted({(e.task_index, e.task) for e in episodes})
    task_ids = np.array([tasks.index((e.task_index, e.task)) for e in episodes], np.int64)
    cols = _frame_columns(episodes, task_ids, fps)
    features = {k: _feature(v) for k, v in cols.items()}
    lengths = [e.length for e in episodes]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    file_numbers = _file_numbers(lengths, sum(v[0].nbytes for v in cols.values()))
    remove_stale_temps(path)
    tmp = temp_beside(path, folder=True)  # its own: exports to one path never share one
    try:
        _write_data_files(tmp, cols, features, offsets, file_numbers)
        episodes_table = _episodes_table(episodes, cols, offsets, file_numbers)
        _write_parquet(tmp / EPISODES_PATH.format(chunk_index=0, file_index=0), episodes_table)
        _write_parquet(tmp / TASKS_PATH, _tasks_table([name for _, name in tasks]))
        stats = {k: {s: v.tolist() for s, v in _stats(x).items()} for k, x in cols.items()}
        _write_json(tmp / STATS_PATH, stats)
        info = _info(features, lengths, len(tasks), fps, ROBOT_TYPES.get(family))
        info["chunkrl"] = {"format_version": FORMAT_VERSION, "env_args": env_args}
        _write_json(tmp / INFO_PATH, info)
        fsync_tree(tmp)
        _replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _frame_columns(episodes: list[Episode], task_ids: np.ndarray, fps: int) -> dict:
    """Every frame's columns, in LeRobot's order: `(N, D)` vectors and `(N,)` scalars."""
    lengths = [e.length for e in episodes]
    frame_index = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    cols = {
        STATE: np.concatenate([e.obs for e in episodes]).astype(np.float32),
        ACTION: np.concatenate([e.actions for e in episodes]).astype(np.float32),
        REWARD: np.concatenate([e.rewards for e in episodes]).astype(np.float32),
        DONE: np.concatenate([e.dones for e in episodes]).astype(bool),
    }
    if any(e.executed_actions is not None for e in episodes):
        # a column exists for every frame or none: episodes without their own repeat `action`
        ran = [e.actions if e.executed_actions is None else e.executed_actions for e in episodes]
        cols[EXECUTED] = np.concatenate(ran).astype(np.float32)
    cols["timestamp"] = (frame_index / fps).astype(np.float32)
    cols["frame_index"] = frame_index
    cols["episode_index"] = np.repeat(np.arange(len(episodes), dtype=np.int64), lengths)
    cols["index"] = np.arange(sum(lengths), dtype=np.int64)
    cols["task_index"] = np.repeat(task_ids, lengths)
    return cols


def _feature(x: np.ndarray) -> dict:
    """LeRobot's feature entry: a scalar column has shape (1,), a vector (D,)."""
    return {"dtype": str(x.dtype), "shape": [x.shape[1] if x.ndim == 2 else 1], "names": None}


def _file_numbers(lengths: list[int], frame_bytes: int) -> list[int]:
    """The data file of each episode: whole episodes, a new file past LeRobot's file size."""
    limit, numbers, size, n = DATA_FILE_MB * 1024**2, [], 0, 0
    for length in lengths:
        if size and size + length * frame_bytes > limit:
            n, size = n + 1, 0
        numbers.append(n)
        size += length * frame_bytes
    return numbers


def _write_data_files(root: Path, cols: dict, features: dict, offsets, file_numbers) -> None:
    # the `datasets` schema LeRobot's own writer stores: vectors read back as fixed-length lists
    hf = {
        k: {"dtype": ft["dtype"], "_type": "Value"}
        if ft["shape"] == [1]
        else {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0]}
        | {"_type": "List"}
        for k, ft in features.items()
    }
    schema_meta = {"huggingface": json.dumps({"info": {"features": hf}})}
    numbers = np.array(file_numbers)
    for n in np.unique(numbers):
        eps = np.flatnonzero(numbers == n)
        lo, hi = offsets[eps[0]], offsets[eps[-1] + 1]
        table = pa.table({k: _arrow_column(v[lo:hi]) for k, v in cols.items()})
        chunk, file = divmod(int(n), CHUNKS_SIZE)
        path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
        _write_parquet(path, table.replace_schema_metadata(schema_meta))


def _arrow_column(x: np.ndarray) -> pa.Array:
    if x.ndim == 2:
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])
    return pa.array(x)


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of a feature over `(N,)` or `(N, D)` frames: each `(1,)` or `(D,)`
    (min and max keep the feature's dtype; quantiles exact, not LeRobot's histogram estimate)."""
    x = x.reshape(len(x), -1)
    f = x.astype(np.float64)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": f.mean(axis=0),
        "std": f.std(axis=0),
        "count": np.array([len(x)]),
    }
    out.update(zip(QUANTILES, np.quantile(f, list(QUANTILES.values()), axis=0)))
    return out


def _episodes_table(episodes: list[Episode], cols: dict, offsets, file_numbers) -> pa.Table:
    """One row per episode, LeRobot's columns then chunkrl's episode attrs."""
    n = len(episodes)
    rows: dict[str, list] = {
        "episode_index": list(range(n)),
        "tasks": [[e.task] for e in episodes],
        "length": [e.length for e in episodes],
        "data/chunk_index": [f // CHUNKS_SIZE for f in file_numbers],
        "data/file_index": [f % CHUNKS_SIZE for f in file_numbers],
        "dataset_from_index": offsets[:-1].tolist(),
        "dataset_to_index": offsets[1:].tolist(),
    }
    for i in range(n):
        for key, x in cols.items():
            for stat, v in _stats(x[offsets[i] : offsets[i + 1]]).items():
                rows.setdefault(f"stats/{key}/{stat}", []).append(v.tolist())
    rows["meta/episodes/chunk_index"] = [0] * n
    rows["meta/episodes/file_index"] = [0] * n
    rows["chunkrl/task_index"] = [int(e.task_index) for e in episodes]
    rows["chunkrl/seed"] = [int(e.seed) for e in episodes]
    rows["chunkrl/success"] = [bool(e.success) for e in episodes]
    rows["chunkrl/executed_actions"] = [e.executed_actions is not None for e in episodes]
    table = pa.table(rows)
    if any(e.final_obs is not None for e in episodes):
        final = [None if e.final_obs is None else e.final_obs.tolist() for e in episodes]
        table = table.append_column(FINAL_OBS, pa.array(final, pa.list_(pa.float32())))
    return table


def _tasks_table(names: list[str]) -> pa.Table:
    """LeRobot reads tasks with pandas, the task name as the index: store pandas' metadata."""
    index = "__index_level_0__"
    pandas_meta = {
        "index_columns": [index],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64"}
            | {"numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": index, "pandas_type": "unicode"}
            | {"numpy_type": "object", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",  # what LeRobot 0.4.4's loader was checked with
    }
    table = pa.table(
        {"task_index": pa.array(range(len(names)), pa.int64()), index: pa.array(names, pa.string())}
    )
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _info(features: dict, lengths: list[int], tasks: int, fps: int, robot: str | None) -> dict:
    episodes = len(lengths)
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot,
        "total_episodes": episodes,
        "total_frames": sum(lengths),
        "total_tasks": tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }


def _write_parquet(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # page checksums: a flipped byte in the data is an error on reading, not silent noise
    pq.write_table(table, path, compression="snappy", write_page_checksum=True)


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=4, ensure_ascii=False) + "\n")


def _replace(tmp: Path, path: Path) -> None:
    """Move the finished folder `tmp` to `path`, replacing what is there: the old folder is
    moved aside first (a folder cannot be renamed over a full one) and put back if the new
    one does not take its place."""
    if path.is_dir():
        aside = temp_beside(path, folder=True)
        os.replace(path, aside / "dataset")
        try:
            os.replace(tmp, path)
        except BaseException:
            os.replace(aside / "dataset", path)  # the old dataset back where it was
            raise
        fsync_parent(path)
        shutil.rmtree(aside, ignore_errors=True)
        return
    if path.exists():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, path)
    fsync_parent(path)


# --- reading ---------------------------------------------------------------------------------
def read_lerobot_meta(path: str | os.PathLike, env: str | None = None) -> dict[str, Any]:
    """The dataset's chunkrl `env_args` plus `num_episodes`, from meta/info.json alone;
    `env`: the suite of a dataset chunkrl did not write."""
    root = Path(path)
    info = _load_info(root)
    return {**_env_args(root, info, env), "num_episodes": int(info.get("total_episodes", 0))}


def read_lerobot(
    path: str | os.PathLike, env: str | None = None
) -> tuple[list[Episode], dict[str, Any]]:
    """All episodes (in episode_index order) and the env_args of a LeRobot dataset folder;
    `env`: the suite of a dataset chunkrl did not write (the module docstring)."""
    root = Path(path)
    info = _load_info(root)
    env_args, own = _env_args(root, info, env), _written_by_chunkrl(info)
    eps = _read_episodes_meta(root, own)
    names = _read_task_names(root)
    optional = [
        c for c in (REWARD, DONE, SUCCESS, EXECUTED, "frame_index") if c in info["features"]
    ]
    frames = _read_frames(root, info, eps, [*REQUIRED_FRAME_COLUMNS, *optional])
    episodes = []
    for i, ep in enumerate(eps):
        rows = _episode_rows(root, frames, ep)
        task_ids = np.unique(frames["task_index"][rows])
        if len(task_ids) != 1 or int(task_ids[0]) not in names:
            raise DatasetError(
                f"LeRobot dataset {root}: episode {ep['episode_index']} has task_index "
                f"{task_ids.tolist()}; chunkrl needs one task per episode, listed in {TASKS_PATH}"
            )
        task = names[int(task_ids[0])]
        if not own:
            ep = {**ep, **_foreign_episode_attrs(root, env_args["tasks"], task, frames, rows)}
            task = env_args["tasks"][ep["chunkrl/task_index"]]
        columns = {"obs": STATE, "actions": ACTION, "rewards": REWARD, "dones": DONE}
        stored = {k: frames[c][rows] for k, c in columns.items() if c in frames}
        if ep.get(FINAL_OBS) is not None:
            stored["next_obs"] = np.asarray(ep[FINAL_OBS], np.float64)[None]
        _check_finite(root, f"episode {i}", stored)  # as stored: before the float32 / bool casts
        episodes.append(_episode(frames, rows, ep, task))
    _check_totals(root, info, episodes, len(frames["index"]))
    if not own:
        _check_sizes(root, env_args["env"], episodes[0])
    return episodes, {**env_args, "num_episodes": len(episodes)}


def _check_totals(root: Path, info: dict, episodes: list[Episode], frames_read: int) -> None:
    """The episodes read against meta/info.json's totals and the data files' frames: a lost
    or doubled episode row would otherwise go unnoticed."""
    claimed = sum(e.length for e in episodes)
    counts = {
        "total_episodes": (info.get("total_episodes"), len(episodes), "episodes"),
        "total_frames": (info.get("total_frames"), claimed, "frames"),
    }
    for key, (want, got, what) in counts.items():
        if want is not None and type(want) is not int:
            raise DatasetError(
                f"LeRobot dataset {root}: meta/info.json's {key} {want!r} is no count"
            )
        if type(want) is int and want != got:
            raise DatasetError(
                f"LeRobot dataset {root}: meta/info.json's {key} is {want}, meta/episodes/ "
                f"holds {got} {what}"
            )
    if frames_read != claimed:
        raise DatasetError(
            f"LeRobot dataset {root}: the data files hold {frames_read} frames, its episodes "
            f"claim {claimed} (meta/episodes/ has lost or doubled rows)"
        )
    widths = {STATE: episodes[0].obs.shape[1], ACTION: episodes[0].actions.shape[1]}
    for key, width in widths.items():
        entry = info["features"].get(key)
        shape = entry.get("shape") if isinstance(entry, dict) else None
        if shape is not None and (not isinstance(shape, (list, tuple)) or list(shape) != [width]):
            raise DatasetError(
                f"LeRobot dataset {root}: meta/info.json gives {key} the shape {shape}, its "
                f"data files hold {width} values a frame"
            )


def _episode(frames: dict, rows: slice, ep: dict, task: str) -> Episode:
    """One episode's frames and attrs; missing reward / done columns: 0 / the last frame."""
    n = rows.stop - rows.start
    own = bool(ep["chunkrl/executed_actions"]) and EXECUTED in frames
    rewards = _scalars(frames[REWARD][rows]) if REWARD in frames else np.zeros(n)
    dones = _scalars(frames[DONE][rows]) if DONE in frames else np.arange(n) == n - 1
    final = ep.get(FINAL_OBS)
    return Episode(
        obs=frames[STATE][rows].astype(np.float32, copy=False),
        actions=frames[ACTION][rows].astype(np.float32, copy=False),
        rewards=rewards.astype(np.float32, copy=False),
        dones=dones.astype(bool, copy=False),
        task=task,
        task_index=int(ep["chunkrl/task_index"]),
        seed=int(ep["chunkrl/seed"]),
        success=bool(ep["chunkrl/success"]),
        executed_actions=frames[EXECUTED][rows].astype(np.float32, copy=False) if own else None,
        final_obs=None if final is None else np.asarray(final, np.float32),
    )


def _scalars(values: np.ndarray) -> np.ndarray:
    """A scalar column stored as one-value lists (shape `(N, 1)`) as `(N,)`; any other shape
    is left for the layout check to name."""
    return values[:, 0] if values.ndim == 2 and values.shape[1] == 1 else values


def _written_by_chunkrl(info: dict) -> bool:
    return isinstance(info.get("chunkrl"), dict)


def _env_args(root: Path, info: dict, env: str | None) -> dict[str, Any]:
    """chunkrl's env_args in meta/info.json, or for a dataset chunkrl did not write those of
    suite `env` (required then)."""
    file = root / INFO_PATH
    written = None
    if _written_by_chunkrl(info):
        written = info["chunkrl"].get("env_args")
        if not isinstance(written, dict) or "env" not in written:
            raise DatasetError(f"LeRobot dataset file {file}: chunkrl.env_args names no env")
    label = f"LeRobot dataset file {file}"
    return suite_env_args(root, written, env, label, f"LeRobot dataset {root.name}")


def _foreign_episode_attrs(root: Path, tasks: list[str], name: str, frames, rows) -> dict:
    """chunkrl's episode attrs for an episode of a dataset chunkrl did not write."""
    if len(tasks) == 1:
        index = 0  # a one-task suite: the dataset's task text describes that task
    elif name in tasks:
        index = tasks.index(name)
    else:
        raise DatasetError(
            f"LeRobot dataset {root}: task {name!r} is none of the suite's tasks "
            f"({', '.join(tasks)}); rename it in {TASKS_PATH}"
        )
    success = bool(frames[SUCCESS][rows].any()) if SUCCESS in frames else True
    return {
        "chunkrl/task_index": index,
        "chunkrl/seed": UNKNOWN_SEED,
        "chunkrl/success": success,
        "chunkrl/executed_actions": False,
    }


def _check_sizes(root: Path, env: str, episode: Episode) -> None:
    """A dataset from elsewhere must hold the suite's observation and action sizes."""
    from chunkrl.envs import space_sizes

    sizes = space_sizes(env)
    want = {STATE: sizes["obs"], ACTION: sizes["actions"]}
    got = {STATE: episode.obs.shape[1], ACTION: episode.actions.shape[1]}
    for key in (STATE, ACTION):
        if got[key] != want[key]:
            raise DatasetError(
                f"LeRobot dataset {root}: {key} has {got[key]} values a frame, {env}'s "
                f"{'observations' if key == STATE else 'actions'} have {want[key]}"
            )


def _load_info(root: Path) -> dict:
    """meta/info.json, checked: v3.0, state features only."""
    file = root / INFO_PATH
    if not file.is_file():
        raise DatasetError(
            f"LeRobot dataset file {file} is missing — is {root} a LeRobot dataset folder "
            "(`chunkrl export --format lerobot` writes one)?"
        )
    try:
        info = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"LeRobot dataset file {file} is not valid JSON ({e})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise DatasetError(f"LeRobot dataset file {file} has no features")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise DatasetError(
            f"LeRobot dataset file {file}: codebase_version {version!r}; chunkrl reads "
            f"{CODEBASE_VERSION} (LeRobot's convert_dataset_v21_to_v30 converts older ones)"
        )
    for key, ft in info["features"].items():
        if isinstance(ft, dict) and ft.get("dtype") in ("image", "video"):
            raise DatasetError(
                f"LeRobot dataset {root}: feature {key!r} holds {ft['dtype']} frames; "
                f"image observations are not supported yet (chunkrl reads {STATE})"
            )
    fps = info.get("fps")
    if fps is not None and not (  # LeRobot writes an int; 30.0 means the same
        type(fps) in (int, float) and math.isfinite(fps) and fps > 0 and float(fps).is_integer()
    ):
        raise DatasetError(
            f"LeRobot dataset file {file}: fps must be a positive integer, got {fps!r}"
        )
    # a dataset from elsewhere may lack rewards and dones; chunkrl's own always has them
    needed = FRAME_COLUMNS if _written_by_chunkrl(info) else REQUIRED_FRAME_COLUMNS
    missing = [k for k in needed if k not in info["features"]]
    if missing:
        raise DatasetError(f"LeRobot dataset file {file} has no feature {', '.join(missing)}")
    ignored = sorted(set(info["features"]) - KNOWN_FEATURES)
    if ignored:
        log.warning("LeRobot dataset %s: ignoring features %s", root, ", ".join(ignored))
    return info


def _read_parquet(file: Path, columns: list[str] | None = None, optional=()) -> pa.Table:
    """`columns` (all, when None) and those of `optional` the file has."""
    if not file.is_file():
        raise DatasetError(f"LeRobot dataset file {file} is missing")
    try:  # the schema first: pyarrow's error for a missing column lists the whole schema
        names = pq.read_schema(file).names
    except (OSError, ValueError, pa.ArrowException) as e:  # ValueError: e.g. bad UTF-8
        raise _unreadable(file, e) from None
    missing = [c for c in columns or [] if c not in names]
    if missing:
        raise DatasetError(f"LeRobot dataset file {file} has no column {', '.join(missing)}")
    if columns is not None:
        columns = [*columns, *(c for c in optional if c in names)]
    try:
        return pq.read_table(file, columns=columns, page_checksum_verification=True)
    except (OSError, ValueError, pa.ArrowException) as e:
        raise _unreadable(file, e) from None


def _unreadable(file: Path, e: Exception) -> DatasetError:
    reason = str(e).splitlines()[0] if str(e) else type(e).__name__
    return DatasetError(f"LeRobot dataset file {file} is not a readable parquet file ({reason})")


def _read_episodes_meta(root: Path, own: bool) -> list[dict]:
    """The episode rows of meta/episodes/*/*.parquet (`own`: chunkrl's columns too)."""
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        first = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        raise DatasetError(f"LeRobot dataset file {first} is missing")
    columns = [*LEROBOT_EPISODE_COLUMNS, *(CHUNKRL_EPISODE_COLUMNS if own else ())]
    tables = [_read_parquet(f, columns, optional=(FINAL_OBS,) if own else ()) for f in files]
    try:
        rows = pa.concat_tables(tables).to_pylist()
    except pa.ArrowException as e:  # files of other schemas
        raise DatasetError(f"LeRobot dataset {root}: meta/episodes/ files differ ({e})") from None
    if not rows:
        raise DatasetError(f"LeRobot dataset {root} holds no episodes ({files[0]} is empty)")
    for row in rows:
        _check_episode_row(root, row)
    rows.sort(key=lambda r: r["episode_index"])
    for a, b in zip(rows, rows[1:]):
        if a["episode_index"] == b["episode_index"]:
            raise DatasetError(
                f"LeRobot dataset {root}: episode_index {a['episode_index']} has two rows in "
                "meta/episodes/"
            )
    return rows


def _check_episode_row(root: Path, row: dict) -> None:
    """Integers where LeRobot and chunkrl store indices and seeds, booleans for chunkrl's
    flags: a bare int() or bool() would turn 0.7 into 0 and "no" into True."""
    for name, value in row.items():
        if name == FINAL_OBS:
            numbers = isinstance(value, list) and all(isinstance(v, float) for v in value)
            if value is not None and not numbers:
                raise DatasetError(
                    f"LeRobot dataset {root}: meta/episodes/ column {name} holds {value!r} "
                    f"(episode_index {row.get('episode_index')!r}), not a list of numbers"
                )
            continue
        flag = name in ("chunkrl/success", "chunkrl/executed_actions")
        ok = isinstance(value, bool) if flag else type(value) is int
        if not ok:
            raise DatasetError(
                f"LeRobot dataset {root}: meta/episodes/ column {name} holds {value!r} "
                f"(episode_index {row.get('episode_index')!r}), not "
                f"{'a boolean' if flag else 'an integer'}"
            )


def _read_task_names(root: Path) -> dict[int, str]:
    """task_index -> task name; the name is the pandas index LeRobot stores."""
    file = root / TASKS_PATH
    table = _read_parquet(file)
    try:
        pandas_meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise DatasetError(
            f"LeRobot dataset file {file}: its pandas metadata is not JSON ({e})"
        ) from None
    if not isinstance(pandas_meta, dict):
        raise DatasetError(f"LeRobot dataset file {file}: its pandas metadata is not a JSON object")
    index = (pandas_meta.get("index_columns") or ["task"])[0]
    if not isinstance(index, str) or {index, "task_index"} - set(table.column_names):
        raise DatasetError(f"LeRobot dataset file {file} has no task names and task_index")
    d = table.to_pydict()
    ids = d["task_index"]
    if any(type(i) is not int for i in ids) or len(set(ids)) != len(ids):
        raise DatasetError(
            f"LeRobot dataset file {file}: task_index must be distinct integers, got {ids}"
        )
    return {i: str(name) for i, name in zip(ids, d[index])}


def _read_frames(root: Path, info: dict, eps: list[dict], columns: list[str]) -> dict:
    """`columns` of every data file the episodes name, as numpy, sorted by frame `index`."""
    pattern = info.get("data_path") or DATA_PATH
    if not isinstance(pattern, str):
        raise DatasetError(
            f"LeRobot dataset file {root / INFO_PATH}: data_path must be a text pattern, "
            f"got {pattern!r}"
        )
    files = dict.fromkeys((int(e["data/chunk_index"]), int(e["data/file_index"])) for e in eps)
    tables = []
    for chunk, file in files:
        try:
            path = root / pattern.format(chunk_index=chunk, file_index=file)
        except (KeyError, IndexError, ValueError) as e:
            raise DatasetError(
                f"LeRobot dataset file {root / INFO_PATH}: data_path {pattern!r} is not a "
                f"pattern of chunk_index and file_index ({type(e).__name__}: {e})"
            ) from None
        table = _read_parquet(path, columns)
        if table.num_rows == 0:
            raise DatasetError(f"LeRobot dataset file {path} has no frames")
        tables.append((path, table))
    frames = {}
    for c in columns:
        parts = [_numpy_column(p, t, c) for p, t in tables]
        if len({part.shape[1:] for part in parts}) > 1:
            raise DatasetError(
                f"LeRobot dataset {root}: column {c} has other widths in other data files "
                f"({', '.join(str(part.shape[1:]) for part in parts)})"
            )
        frames[c] = np.concatenate(parts)
    order = np.argsort(frames["index"], kind="stable")
    return {c: v[order] for c, v in frames.items()}


def _numpy_column(file: Path, table: pa.Table, name: str) -> np.ndarray:
    """A column as `(N,)` or, for list columns, `(N, D)`; ragged or null values are refused."""
    col = table.column(name).combine_chunks()
    if col.null_count:
        raise DatasetError(f"LeRobot dataset file {file}: column {name} has null values")
    t = col.type
    if not (pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)):
        return _numbers(file, name, col.to_numpy(zero_copy_only=False))
    flat = col.flatten()
    if len(col) and (flat.null_count or len(flat) % len(col)):
        raise DatasetError(f"LeRobot dataset file {file}: column {name} is ragged or has nulls")
    values = flat.to_numpy(zero_copy_only=False).reshape(len(col), -1)
    if not pa.types.is_fixed_size_list(t) and len(set(col.value_lengths().to_pylist())) > 1:
        raise DatasetError(f"LeRobot dataset file {file}: column {name} is ragged")
    return _numbers(file, name, values)


def _numbers(file: Path, name: str, values: np.ndarray) -> np.ndarray:
    if values.dtype.kind not in "biuf":
        raise DatasetError(
            f"LeRobot dataset file {file}: column {name} holds {values.dtype} values, not numbers"
        )
    return values


def _episode_rows(root: Path, frames: dict, ep: dict) -> slice:
    """Where an episode's frames sit in the sorted frames (its dataset_from/to_index)."""
    lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
    start, stop = np.searchsorted(frames["index"], [lo, hi])
    ok = (
        stop - start == hi - lo > 0
        and (frames["episode_index"][start:stop] == ep["episode_index"]).all()
    )
    if not ok:
        raise DatasetError(
            f"LeRobot dataset {root}: episode {ep['episode_index']}'s frames {lo}..{hi} are "
            "not all in its data file (truncated or corrupt data/)"
        )
    task = frames["task_index"][start:stop]
    if (task != np.round(task)).any():  # int() would turn 0.7 into task 0
        raise DatasetError(
            f"LeRobot dataset {root}: episode {ep['episode_index']} has a task_index that is "
            "not a whole number"
        )
    steps = frames.get("frame_index")
    if steps is not None and not np.array_equal(steps[start:stop], np.arange(stop - start)):
        raise DatasetError(
            f"LeRobot dataset {root}: episode {ep['episode_index']}'s frame_index is not "
            f"0 .. {stop - start - 1} in the order of index (frames missing or out of order)"
        )
    return slice(int(start), int(stop))


# --- `chunkrl export` -------------------------------------------------------------------------
@dataclass
class ExportConfig:
    """`chunkrl export`: convert a dataset between chunkrl's HDF5 and LeRobot's format."""

    dataset: Path
    """The dataset to read: an .h5 file (`chunkrl collect`) or a LeRobot dataset folder."""
    out: Path
    """Where to write: a folder (--format lerobot) or an .h5 file (--format hdf5)."""
    format: Literal["lerobot", "hdf5"] = "lerobot"
    """lerobot: a LeRobot v3.0 folder (LeRobot 0.4.4's `LeRobotDataset(repo_id, root=OUT)`
    loads it); hdf5: chunkrl's robomimic layout, the demos and attributes of the dataset it
    was exported from (groups chunkrl does not read, such as states and mask, are not carried)."""
    env: str | None = None
    """A dataset chunkrl did not write (a LeRobot folder, a robomimic .h5): the suite its
    episodes come from (e.g. pusht/pusht); its observations and actions must have that
    suite's sizes."""
    fps: int | None = None
    """--format lerobot: frames per second (default: the suite's control rate, MetaWorld 80,
    ALOHA 50, Push-T 10)."""
    overwrite: bool = False
    """Replace `out` if it exists."""

    def validate(self) -> None:
        as_paths(self, ("dataset", "out"))
        if self.fps is not None and self.fps < 1:
            raise ConfigError(f"fps must be >= 1, got {self.fps}")
        if self.out.resolve() == self.dataset.resolve():
            raise ConfigError(f"out {self.out} is the dataset being read; write elsewhere")
        if self.format == "hdf5":
            check_output_file(self.out, self.overwrite)
        else:
            check_output_folder(self.out, self.overwrite, "meta/info.json", "a LeRobot dataset")


def export_dataset(cfg: ExportConfig) -> dict[str, Any]:
    """Read `cfg.dataset` (either format) and write it to `cfg.out` in `cfg.format`."""
    cfg.validate()
    episodes, meta = read_episodes(cfg.dataset, cfg.env)
    # read_meta adds the episode count; it is not part of the env_args the dataset was made with
    env_args = {k: v for k, v in meta.items() if k != "num_episodes"}
    if cfg.format == "lerobot":
        # a LeRobot folder keeps its own rate unless told otherwise
        fps = cfg.fps or (_load_info(cfg.dataset).get("fps") if cfg.dataset.is_dir() else None)
        fps = int(fps) if fps is not None else None
        write_lerobot(cfg.out, episodes, env_args, fps)
    else:
        write_episodes(cfg.out, episodes, env_args)
    frames = sum(e.length for e in episodes)
    return {"out": cfg.out, "format": cfg.format, "episodes": len(episodes), "frames": frames}
