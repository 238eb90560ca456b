"""LeRobot datasets: HDF5 -> LeRobot -> HDF5 is exact, LeRobot 0.4.4's own loader reads the
export, and image features, missing and corrupt files are refused in one line.

LeRobot pins torch<2.11, so `make` installs it beside the venv (`pip install --target
.venv/lerobot`, the Makefile's install step); this file puts that folder on sys.path and
stubs the modules its dataset loader imports but never calls for state-only data
(chunkrl.data.lerobot_import)."""

import copy
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from chunkrl.cli import main
from chunkrl.core import ConfigError, DatasetError
from chunkrl.data import UNKNOWN_SEED, Episode, read_episodes, read_meta, write_episodes
from chunkrl.data.lerobot import read_lerobot, write_lerobot
from chunkrl.data.lerobot_import import drop_stub_modules, missing_stub_finder

DEMOS = Path(__file__).parent / "data" / "mt10_2.h5"  # 2 scripted demos per MT10 task
LEROBOT_DIR = Path(sys.prefix) / "lerobot"
STUBBED = ("torchvision", "av", "accelerate")  # imported at module level, unused for state


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "mt10_2"
    assert main(["export", "--dataset", str(DEMOS), "--format", "lerobot", "--out", str(out)]) == 0
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _one_line_error(capsys, rc) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    return err


def _assert_same_hdf5(a: h5py.Group, b: h5py.Group) -> None:
    """Same groups, datasets (dtype, shape, bytes) and attrs (value and type), recursively."""
    assert set(a.attrs) == set(b.attrs), a.name
    for k in a.attrs:
        x, y = a.attrs[k], b.attrs[k]
        assert type(x) is type(y) and np.array_equal(x, y), (a.name, k, x, y)
    assert set(a) == set(b), a.name
    for k in a:
        if isinstance(a[k], h5py.Group):
            _assert_same_hdf5(a[k], b[k])
        else:
            assert (a[k].dtype, a[k].shape) == (b[k].dtype, b[k].shape), a[k].name
            assert a[k][()].tobytes() == b[k][()].tobytes(), a[k].name


def _noisy_demos(path: Path) -> Path:
    """Two tasks, one demo with executed_actions (noisy collection) and one without."""
    rng = np.random.default_rng(0)
    eps = []
    for i, (task, ran) in enumerate([("b", True), ("a", False)]):
        T = 6 + i
        actions = rng.standard_normal((T, 2)).astype(np.float32)
        eps.append(
            Episode(
                obs=rng.standard_normal((T, 3)).astype(np.float32),
                actions=actions,
                rewards=rng.standard_normal(T).astype(np.float32),
                dones=np.eye(T)[-1].astype(bool),
                task=task,
                task_index=1 - i,
                seed=7 + i,
                success=bool(i),
                executed_actions=actions + np.float32(0.1) if ran else None,
                final_obs=rng.standard_normal(3).astype(np.float32) if ran else None,
            )
        )
    write_episodes(path, eps, {"env": "metaworld/mt10", "tasks": ["a", "b"], "noise": 0.1})
    return path


@pytest.mark.parametrize("source", ["mt10_2", "noisy"])
def test_hdf5_lerobot_hdf5_round_trip_is_exact(source, tmp_path):
    if source == "mt10_2":  # the stored file is format 1: as this version writes it first
        src = tmp_path / "mt10_2.h5"
        assert main(["export", "--dataset", str(DEMOS), "--format", "hdf5", "--out", str(src)]) == 0
    else:
        src = _noisy_demos(tmp_path / "noisy.h5")
    folder, back = tmp_path / "lr", tmp_path / "back.h5"
    assert main(["export", "--dataset", str(src), "--out", str(folder)]) == 0
    assert main(["export", "--dataset", str(folder), "--format", "hdf5", "--out", str(back)]) == 0
    with h5py.File(src) as a, h5py.File(back) as b:
        _assert_same_hdf5(a, b)
    episodes, meta = read_episodes(folder)
    assert meta["num_episodes"] == len(episodes)
    if source == "noisy":
        assert episodes[0].executed_actions is not None and episodes[1].executed_actions is None
        # the last observation (HDF5's next_obs) crosses LeRobot in chunkrl's episode column
        assert episodes[0].final_obs is not None and episodes[1].final_obs is None
        with h5py.File(back) as b:
            assert "next_obs" in b["data/demo_0"] and "next_obs" not in b["data/demo_1"]


def test_layout_is_lerobot_v30(exported):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80  # MetaWorld's control rate
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (20, 1473, 10)
    for f in [
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ]:
        assert (exported / f).is_file(), f
    assert info["features"]["observation.state"] == {
        "dtype": "float32",
        "shape": [49],
        "names": None,
    }
    assert info["features"]["next.done"]["dtype"] == "bool"
    meta = read_meta(exported)  # from info.json alone, as for an .h5 file
    assert meta["env"] == "metaworld/mt10" and meta["num_episodes"] == 20


@pytest.fixture(scope="module")
def lerobot_dataset_cls(tmp_path_factory):
    """LeRobot 0.4.4's LeRobotDataset, imported offline from the folder `make` installs."""
    if not (LEROBOT_DIR / "lerobot").is_dir():
        pytest.fail(f"LeRobot 0.4.4 is not in {LEROBOT_DIR}: run `make test` (its install step)")
    finder = missing_stub_finder(STUBBED)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_OFFLINE", "1")
        mp.setenv("HF_DATASETS_OFFLINE", "1")
        mp.setenv("HF_HOME", str(tmp_path_factory.mktemp("hf_home")))  # caches stay in tmp
        mp.syspath_prepend(str(LEROBOT_DIR))
        mp.setattr(sys, "meta_path", [finder, *sys.meta_path])
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        yield LeRobotDataset
    drop_stub_modules()  # the stubs must not stand in for real modules in later tests


def test_lerobots_loader_reads_the_export(lerobot_dataset_cls, exported):
    h = 4
    ds = lerobot_dataset_cls(
        repo_id="chunkrl/mt10_2",
        root=exported,
        delta_timestamps={"action": [k / 80 for k in range(h)]},  # action chunks of h
    )
    episodes, _ = read_episodes(DEMOS)
    assert (len(ds), ds.num_episodes, ds.fps) == (1473, 20, 80)
    frames = ds.hf_dataset.with_format("numpy")
    for key, field in [
        ("observation.state", "obs"),
        ("action", "actions"),
        ("next.reward", "rewards"),
    ]:
        want = np.concatenate([getattr(e, field) for e in episodes])
        np.testing.assert_array_equal(np.stack(frames[key]).reshape(want.shape), want)
    for ep_idx in (0, 7, 19):
        e = episodes[ep_idx]
        start = sum(x.length for x in episodes[:ep_idx])
        for t in (0, e.length - 2):
            item = ds[start + t]
            assert item["task"] == e.task and int(item["episode_index"]) == ep_idx
            np.testing.assert_array_equal(item["observation.state"].numpy(), e.obs[t])
            chunk, pad = item["action"].numpy(), item["action_is_pad"].numpy()
            n = min(h, e.length - t)  # past the episode's end: padded with its last action
            np.testing.assert_array_equal(chunk[:n], e.actions[t : t + n])
            assert pad.tolist() == [False] * n + [True] * (h - n)
    all_actions = np.concatenate([e.actions for e in episodes])
    np.testing.assert_allclose(ds.meta.stats["action"]["mean"], all_actions.mean(0), atol=1e-6)
    assert list(ds.meta.episodes["length"]) == [e.length for e in episodes]


def test_lerobots_loader_reads_an_export_with_final_observations(lerobot_dataset_cls, tmp_path):
    """chunkrl's extra episode column (the last observation, null where unknown) leaves
    LeRobot's loader as it was: the same frames and episodes."""
    folder = tmp_path / "lr"
    src = _noisy_demos(tmp_path / "noisy.h5")
    assert main(["export", "--dataset", str(src), "--out", str(folder)]) == 0
    ds = lerobot_dataset_cls(repo_id="chunkrl/noisy", root=folder)
    episodes, _ = read_episodes(src)
    assert (len(ds), ds.num_episodes) == (sum(e.length for e in episodes), 2)
    assert list(ds.meta.episodes["length"]) == [e.length for e in episodes]
    np.testing.assert_array_equal(ds[0]["observation.state"].numpy(), episodes[0].obs[0])


def test_big_datasets_split_into_several_data_files(lerobot_dataset_cls, tmp_path, monkeypatch):
    """Past LeRobot's data file size (100 MB; here 20 kB) whole episodes go to the next file."""
    import chunkrl.data.lerobot as lerobot_format

    monkeypatch.setattr(lerobot_format, "DATA_FILE_MB", 0.02)
    folder = tmp_path / "split"
    episodes, meta = read_episodes(DEMOS)
    write_lerobot(folder, episodes, {k: v for k, v in meta.items() if k != "num_episodes"})
    assert len(list((folder / "data/chunk-000").glob("file-*.parquet"))) > 5
    back, _ = read_lerobot(folder)
    for a, b in zip(episodes, back):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
    ds = lerobot_dataset_cls(repo_id="chunkrl/split", root=folder)
    assert len(ds) == 1473
    np.testing.assert_array_equal(ds[1472]["action"].numpy(), episodes[-1].actions[-1])


def test_train_takes_a_lerobot_folder(exported, tmp_path):
    rc = main(
        [
            "train",
            "--dataset",
            str(exported),
            "--run.run-dir",
            str(tmp_path / "r"),
            "--optim.steps",
            "5",
            "--eval.episodes",
            "0",
            "--run.no-progress",
        ]
    )
    assert rc == 0 and (tmp_path / "r" / "policy.safetensors").exists()


def _lerobot_written(cls, root: Path, state_dim: int, tasks: list[str]) -> list[tuple]:
    """A state-only dataset written by LeRobot's own writer, one episode per task text (no
    reward or done features: LeRobot's scalar features do not encode under numpy 2.4)."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    ds = cls.create("elsewhere/toy", fps=10, features=features, root=root, use_videos=False)
    rng, written = np.random.default_rng(0), []
    for i, task in enumerate(tasks):
        obs = rng.standard_normal((5 + i, state_dim)).astype(np.float32)
        actions = rng.uniform(-1, 1, (5 + i, 2)).astype(np.float32)
        for o, a in zip(obs, actions):
            ds.add_frame({"observation.state": o, "action": a, "task": task})
        ds.save_episode()
        written.append((obs, actions))
    ds.finalize()
    return written  # (observations, actions) per episode


def test_a_dataset_lerobot_wrote_converts_with_the_suite_named(
    lerobot_dataset_cls, tmp_path, capsys
):
    folder = tmp_path / "theirs"
    written = _lerobot_written(lerobot_dataset_cls, folder, 22, ["Push the T", "push it", "x"])
    capsys.readouterr()  # the writer's progress bars
    rc = main(["train", "--dataset", str(folder), "--run.run-dir", str(tmp_path / "r")])
    err = _one_line_error(capsys, rc)
    assert "names no chunkrl env" in err and f"chunkrl export --dataset {folder} --env" in err
    out = tmp_path / "ours.h5"
    rc = main(["export", "--dataset", str(folder), "--env", "aloha/insertion", "--out", str(out)])
    err = _one_line_error(capsys, rc)
    assert "observation.state has 22 values a frame" in err and "aloha/insertion" in err
    args = ["export", "--dataset", str(folder), "--env", "pusht/pusht", "--format", "hdf5"]
    assert main([*args, "--out", str(out)]) == 0
    episodes, meta = read_episodes(out)
    assert meta["env"] == "pusht/pusht" and meta["num_episodes"] == 3
    for e, (obs, actions) in zip(episodes, written):  # each task text is Push-T's one task
        np.testing.assert_array_equal(e.obs, obs)
        np.testing.assert_array_equal(e.actions, actions)
        assert (e.task, e.task_index, e.seed, e.success) == ("pusht", 0, UNKNOWN_SEED, True)
        assert e.rewards.tolist() == [0.0] * e.length
        assert e.dones.tolist() == [False] * (e.length - 1) + [True]
    assert main([*args[:-2], "--format", "lerobot", "--out", str(tmp_path / "ours")]) == 0
    assert read_episodes(tmp_path / "ours")[1]["env"] == "pusht/pusht"  # chunkrl's now


def test_a_multitask_suite_needs_its_task_names(lerobot_dataset_cls, tmp_path):
    """MT10's 49-d observations with 2-d actions (MT10's are 4-d): the names map, then the
    sizes are refused; a task text that is no MT10 task is refused by name."""
    folder = tmp_path / "theirs"
    _lerobot_written(lerobot_dataset_cls, folder, 49, ["push-v3", "reach-v3"])
    with pytest.raises(DatasetError, match="action has 2 values a frame, metaworld/mt10's"):
        read_lerobot(folder, "metaworld/mt10")
    shutil.rmtree(folder)
    _lerobot_written(lerobot_dataset_cls, folder, 49, ["reach-v3", "open the door"])
    with pytest.raises(DatasetError, match="task 'open the door' is none of the suite's tasks"):
        read_lerobot(folder, "metaworld/mt10")


def test_demo_starts_refuse_demos_without_env_seeds():
    from chunkrl.algos import PPO_PRESETS
    from chunkrl.algos.ppo_setup import _starts

    demo = read_episodes(DEMOS)[0][0]
    demo.seed = UNKNOWN_SEED
    cfg = copy.deepcopy(PPO_PRESETS["mt10-500k"])
    cfg.starts = replace(cfg.starts, demo_starts=0.5)
    with pytest.raises(ConfigError, match="--starts.demo-starts 0"):
        _starts(cfg, [demo])


@pytest.mark.parametrize("dtype", ["image", "video"])
def test_image_features_are_refused(exported, tmp_path, capsys, dtype):
    folder = _copy(exported, tmp_path / "img")
    info = json.loads((folder / "meta/info.json").read_text())
    shape = {"dtype": dtype, "shape": [96, 96, 3], "names": ["height", "width", "channels"]}
    info["features"]["observation.images.top"] = shape
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="'observation.images.top'.*image observations are not"):
        read_episodes(folder)
    rc = main(["train", "--dataset", str(folder), "--run.run-dir", str(tmp_path / "r")])
    assert "image observations are not supported yet" in _one_line_error(capsys, rc)
    assert not (tmp_path / "r").exists()


def _remove(path: Path) -> None:
    path.unlink()


def _garble(path: Path) -> None:
    path.write_bytes(b"not what it should be")


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_bytes(path: Path) -> None:
    """Damage inside the data pages (they start after the 4-byte magic): parsable, wrong."""
    data = bytearray(path.read_bytes())
    for i in range(len(data) // 4, len(data) // 4 + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def _drop_chunkrl_entry(path: Path) -> None:
    info = json.loads(path.read_text())
    del info["chunkrl"]
    path.write_text(json.dumps(info))


def _drop_reward_column(path: Path) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["next.reward"]), path)


def _fps_as_text(path: Path) -> None:
    info = json.loads(path.read_text())
    info["fps"] = "30"
    path.write_text(json.dumps(info))


def _bad_pandas_metadata(path: Path) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {**(table.schema.metadata or {}), b"pandas": b"{not json"}
    pq.write_table(table.replace_schema_metadata(meta), path)


@pytest.mark.parametrize(
    "file, damage, message",
    [
        ("data/chunk-000/file-000.parquet", _drop_reward_column, "has no column next.reward$"),
        ("meta/info.json", _fps_as_text, "fps must be a positive integer, got '30'"),
        ("meta/tasks.parquet", _bad_pandas_metadata, "pandas metadata is not JSON"),
        ("meta/info.json", _remove, "is missing"),
        ("meta/info.json", _garble, "is not valid JSON"),
        ("meta/info.json", _drop_chunkrl_entry, "names no chunkrl env"),
        ("meta/tasks.parquet", _remove, "is missing"),
        ("meta/episodes/chunk-000/file-000.parquet", _truncate, "not a readable parquet"),
        ("data/chunk-000/file-000.parquet", _remove, "is missing"),
        ("data/chunk-000/file-000.parquet", _garble, "not a readable parquet"),
        ("data/chunk-000/file-000.parquet", _flip_bytes, "not a readable parquet.*checksum"),
    ],
)
def test_missing_or_corrupt_files_are_refused(exported, tmp_path, capsys, file, damage, message):
    folder = _copy(exported, tmp_path / "bad")
    damage(folder / file)
    with pytest.raises(DatasetError, match=message) as err:
        read_lerobot(folder)
    assert str(folder / file) in str(err.value)
    rc = main(
        ["export", "--dataset", str(folder), "--format", "hdf5", "--out", str(tmp_path / "x.h5")]
    )
    assert str(folder / file) in _one_line_error(capsys, rc)
    assert not (tmp_path / "x.h5").exists()


def test_export_refuses_to_overwrite_and_replaces_with_overwrite(exported, tmp_path, capsys):
    folder = _copy(exported, tmp_path / "lr")
    rc = main(["export", "--dataset", str(DEMOS), "--out", str(folder)])
    assert "exists; pass --overwrite" in _one_line_error(capsys, rc)
    eps = read_episodes(DEMOS)[0][:2]
    write_lerobot(folder, eps, {"env": "pusht/pusht", "tasks": ["x"]})
    assert json.loads((folder / "meta/info.json").read_text())["fps"] == 10  # Push-T's rate
    back, meta = read_lerobot(folder)
    assert len(back) == 2 and meta["env"] == "pusht/pusht"
    assert not list(tmp_path.glob(".lr.*"))  # no temp folder left behind


def test_a_lerobot_to_lerobot_export_keeps_the_frame_rate(tmp_path):
    first, again = tmp_path / "a", tmp_path / "b"
    assert main(["export", "--dataset", str(DEMOS), "--out", str(first), "--fps", "7"]) == 0
    assert main(["export", "--dataset", str(first), "--out", str(again)]) == 0
    assert json.loads((again / "meta/info.json").read_text())["fps"] == 7


EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
DATA_FILE = "data/chunk-000/file-000.parquet"


def _rewrite(path: Path, change) -> None:
    import pyarrow.parquet as pq

    pq.write_table(change(pq.read_table(path)), path)


def _set_column(table, name: str, values, type_=None):
    import pyarrow as pa

    return table.set_column(table.column_names.index(name), name, pa.array(values, type_))


def _drop_episode_row(t):
    import pyarrow as pa

    return pa.concat_tables([t.slice(0, 4), t.slice(5)])


def _double_episode_row(t):
    import pyarrow as pa

    return pa.concat_tables([t, t.slice(0, 1)])


def _success_as_text(t):
    return _set_column(t, "chunkrl/success", ["no"] * len(t))


def _task_index_as_float(t):
    return _set_column(t, "chunkrl/task_index", [0.7] * len(t))


def _done_as_a_half(t):  # another writer's float column
    return _set_column(t, "next.done", [0.5] * len(t))


def _frame_task_as_float(t):
    return _set_column(t, "task_index", [0.7] * len(t))


def _frames_repeated(t):
    return _set_column(t, "frame_index", [7] * len(t))


def _no_frames(t):
    return t.slice(0, 0)


def _state_with_a_nan(t):
    values = [list(v.as_py()) for v in t.column("observation.state")]
    values[3][2] = float("nan")
    return _set_column(t, "observation.state", values, t.schema.field("observation.state").type)


def _state_as_text(t):
    return _set_column(t, "observation.state", [str(v) for v in t.column("observation.state")])


@pytest.mark.parametrize(
    "file, change, message",
    [
        (EPISODES_FILE, _drop_episode_row, "total_episodes is 20, meta/episodes/ holds 19"),
        (EPISODES_FILE, _double_episode_row, "episode_index 0 has two rows"),
        (EPISODES_FILE, _success_as_text, "chunkrl/success holds 'no' .*not a boolean"),
        (EPISODES_FILE, _task_index_as_float, "chunkrl/task_index holds 0.7 .*not an integer"),
        (DATA_FILE, _state_as_text, "column observation.state holds .* not numbers"),
        (DATA_FILE, _state_with_a_nan, r"episode 0 has non-finite values in obs"),
        (DATA_FILE, _done_as_a_half, "episode 0 dones must be 0 or 1"),
        (DATA_FILE, _frame_task_as_float, "episode 0 has a task_index that is not a whole"),
        (DATA_FILE, _frames_repeated, r"episode 0's frame_index is not 0 \.\. \d+ in the order"),
        (DATA_FILE, _no_frames, "file-000.parquet has no frames$"),
    ],
)
def test_inconsistent_episode_rows_and_columns_are_refused(
    exported, tmp_path, file, change, message
):
    """Rows lost or doubled, and values a bare int() / bool() would coerce ("no" -> True)."""
    folder = _copy(exported, tmp_path / "bad")
    _rewrite(folder / file, change)
    with pytest.raises(DatasetError, match=message):
        read_lerobot(folder)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("total_episodes", "two", "meta/info.json's total_episodes 'two' is no count$"),
        ("features", None, r"gives observation.state the shape \[10\], its data files hold"),
    ],
)
def test_info_totals_and_shapes_must_match_the_data(exported, tmp_path, key, value, message):
    folder = _copy(exported, tmp_path / "info")
    info = json.loads((folder / "meta/info.json").read_text())
    if key == "features":
        info["features"]["observation.state"]["shape"] = [10]
    else:
        info[key] = value
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=message):
        read_lerobot(folder)


def test_frames_no_episode_claims_are_refused_when_the_totals_agree(exported, tmp_path):
    folder = _copy(exported, tmp_path / "unclaimed")
    _rewrite(folder / EPISODES_FILE, _drop_episode_row)
    info = json.loads((folder / "meta/info.json").read_text())
    lost = read_lerobot(exported)[0][4].length
    info["total_episodes"], info["total_frames"] = 19, info["total_frames"] - lost
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=f"data files hold {info['total_frames'] + lost} frames"):
        read_lerobot(folder)


def test_a_killed_writers_temp_files_are_removed_and_a_moved_dataset_put_back(tmp_path):
    import os
    import subprocess

    from chunkrl.core.io import remove_stale_temps

    dead = subprocess.Popen(["true"])
    dead.wait()  # its pid names no live process
    out = tmp_path / "lr"
    stale = tmp_path / f".lr.{dead.pid}.abc.tmp"  # a temp folder whose writer is gone
    (stale / "dataset" / "meta").mkdir(parents=True)
    remove_stale_temps(out)
    assert (out / "meta").is_dir() and not stale.exists()  # the moved-aside dataset is back
    mine = tmp_path / f".lr.{os.getpid()}.x.tmp"  # a live writer's: kept
    mine.write_text("")
    remove_stale_temps(out)
    assert mine.exists()


def test_other_writers_list_kinds_and_one_value_lists_read_the_same(exported, tmp_path):
    """Polars writes large_list columns; some writers store a scalar feature as [x]."""
    import pyarrow as pa

    folder = _copy(exported, tmp_path / "lists")

    def other_kinds(t):
        state = [list(v) for v in t.column("observation.state").to_pylist()]
        t = _set_column(t, "observation.state", state, pa.large_list(pa.float32()))
        rewards = [[r] for r in t.column("next.reward").to_pylist()]
        return _set_column(t, "next.reward", rewards, pa.list_(pa.float32()))

    _rewrite(folder / DATA_FILE, other_kinds)
    want, got = read_lerobot(exported)[0], read_lerobot(folder)[0]
    for a, b in zip(want, got):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.rewards, b.rewards)


def test_a_bad_data_path_and_repeated_task_indices_are_refused(exported, tmp_path):
    folder = _copy(exported, tmp_path / "path")
    info = json.loads((folder / "meta/info.json").read_text())
    info["data_path"] = "data/{episode_chunk:03d}/x.parquet"
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="data_path .* is not a pattern of chunk_index"):
        read_lerobot(folder)
    info["data_path"] = 5
    (folder / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="data_path must be a text pattern, got 5$"):
        read_lerobot(folder)
    folder = _copy(exported, tmp_path / "tasks")
    _rewrite(folder / "meta/tasks.parquet", lambda t: _set_column(t, "task_index", [0] * len(t)))
    with pytest.raises(DatasetError, match="task_index must be distinct integers"):
        read_lerobot(folder)


def test_writers_of_one_path_never_share_a_temp_folder(tmp_path):
    from chunkrl.core.io import temp_beside

    a, b = temp_beside(tmp_path / "out", folder=True), temp_beside(tmp_path / "out", folder=True)
    assert a != b and a.is_dir() and b.is_dir() and a.name.startswith(".out.")
