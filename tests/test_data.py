import json
import os
import re
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from chunkrl.core import DatasetError
from chunkrl.data import Episode, Normalizer, make_chunk_windows, read_episodes, write_episodes
from chunkrl.data.windows import chunk_indices


def _ep(T, task="a", idx=0, seed=0):
    return Episode(
        obs=np.arange(T * 3, dtype=np.float32).reshape(T, 3),
        actions=np.arange(T * 2, dtype=np.float32).reshape(T, 2),
        rewards=np.ones(T, np.float32),
        dones=np.eye(T)[-1].astype(bool),
        task=task,
        task_index=idx,
        seed=seed,
        success=True,
    )


def test_hdf5_round_trip_robomimic_layout(tmp_path):
    eps = [_ep(5), _ep(3, "b", 1, 9)]
    path = tmp_path / "d.h5"
    write_episodes(path, eps, {"env": "x", "tasks": ["a", "b"]})
    with h5py.File(path) as f:
        assert set(f["data/demo_1"]) == {"obs", "actions", "rewards", "dones"}
        assert list(f["data/demo_1/obs"]) == ["state"]  # robomimic's obs/<key>
        assert f["data/demo_1"].attrs["task"] == "b" and f["data/demo_1"].attrs["length"] == 3
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "chunkrl/x" and env_args["type"] == 2  # robomimic's
    back, meta = read_episodes(path)
    assert meta["env"] == "x" and meta["num_episodes"] == 2
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.dones, b.dones)
        assert (a.task, a.seed, a.task_index) == (b.task, b.seed, b.task_index)


def test_chunk_windows_pad_and_mask():
    idx, mask = chunk_indices(3, 4)
    np.testing.assert_array_equal(idx, [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2]])
    np.testing.assert_array_equal(mask, [[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0]])
    w = make_chunk_windows([_ep(3), _ep(2)], 4)
    assert len(w) == 5  # every step starts a window; none dropped
    assert w.actions.shape == (5, 4, 2)
    torch.testing.assert_close(w.actions[2, 0], torch.tensor([4.0, 5.0]))
    torch.testing.assert_close(w.actions[2, 3], torch.tensor([4.0, 5.0]))  # padded with last
    assert w.mask[3].tolist() == [True, True, False, False]


def test_missing_dataset(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        read_episodes(tmp_path / "nope.h5")


def test_corrupt_dataset(tmp_path):
    p = tmp_path / "bad.h5"
    p.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        read_episodes(p)
    q = tmp_path / "empty.h5"
    with h5py.File(q, "w") as f:
        f.create_group("other")
    with pytest.raises(DatasetError, match="no group data/"):
        read_episodes(q)
    with h5py.File(q, "w") as f:
        f["data"] = np.zeros(3)  # a dataset named data, not the group
    with pytest.raises(DatasetError, match="no group data/"):
        read_episodes(q)


def test_a_flipped_bit_in_a_demo_is_an_error_not_other_numbers(tmp_path):
    path = tmp_path / "d.h5"
    write_episodes(path, [_ep(5), _ep(4, seed=1)], {"env": "x", "tasks": ["a"]})
    with h5py.File(path) as f:
        offset = f["data/demo_1/actions"].id.get_chunk_info(0).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset + 3] ^= 0x10  # one bit of the first action
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="data/demo_1 is incomplete or corrupt"):
        read_episodes(path)


def test_malformed_demos_name_their_fields(tmp_path):
    path = tmp_path / "d.h5"
    write_episodes(path, [_ep(5)], {"env": "x", "tasks": ["a"]})
    with h5py.File(path, "r+") as f:
        f["data/demo_0"].attrs["num_samples"] = 99
    with pytest.raises(DatasetError, match=r"data/demo_0 num_samples 99 but 5 steps"):
        read_episodes(path)
    with h5py.File(path, "r+") as f:
        f["data/demo_0"].attrs["num_samples"] = 5
    with h5py.File(path, "r+") as f:
        del f["data/demo_0/rewards"]
        f["data/demo_0/rewards"] = np.ones(4, np.float32)
    with pytest.raises(DatasetError, match=r"differ in steps \(actions 5, rewards 4, dones 5"):
        read_episodes(path)
    with h5py.File(path, "r+") as f:
        del f["data/demo_0/actions"]
        f.create_group("data/demo_0/actions")
    with pytest.raises(DatasetError, match="data/demo_0/actions is not a dataset"):
        read_episodes(path)
    for odd in ("abc", h5py.Empty("f4")):  # h5py reads these as bytes and h5py.Empty
        with h5py.File(path, "r+") as f:
            del f["data/demo_0/actions"]
            f.create_dataset("data/demo_0/actions", data=odd)
        with pytest.raises(DatasetError, match=r"data/demo_0 actions is no array \((bytes|Empty)"):
            read_episodes(path)


def _poisoned(tmp_path, field="actions", value=np.nan):
    """A valid dataset of three demos with one bad value in demo_1's `field` at step 2."""
    path = tmp_path / "bad.h5"
    eps = [_ep(5), _ep(4, seed=1), _ep(3, seed=2)]
    eps[1].executed_actions = eps[1].actions.copy()
    write_episodes(path, eps, {"env": "metaworld/reach-v3", "tasks": ["a"]})
    with h5py.File(path, "r+") as f:
        arr = f[f"data/demo_1/{'obs/state' if field == 'obs' else field}"]
        if arr.ndim == 1:
            arr[2] = value
        else:
            arr[2, 1] = value
    return path


@pytest.mark.parametrize(
    ("field", "value"),
    [("actions", np.nan), ("obs", np.inf), ("rewards", -np.inf), ("executed_actions", np.nan)],
)
def test_non_finite_values_are_refused_at_load(tmp_path, field, value):
    path = _poisoned(tmp_path, field, value)
    msg = f"dataset {path}: demo_1 has non-finite values in {field} (first at step 2)"
    with pytest.raises(DatasetError) as e:
        read_episodes(path)
    assert str(e.value) == msg


def _ragged(ep):
    ep.obs = ep.obs[:, :2]
    return ep


def _flat(ep):
    ep.obs = ep.obs[:, 0]
    return ep


def _far_task(ep):
    ep.task_index = 5
    return ep


def _misnamed_task(ep):
    ep.task = "nonsense"
    return ep


def _wide_executed(ep):
    ep.executed_actions = np.zeros((ep.length, 5), np.float32)
    return ep


@pytest.mark.parametrize(
    ("env_args", "change", "says"),
    [
        ({"env": "x"}, None, "env_args must name the env and list its tasks"),
        ({"tasks": ["a"]}, None, "'s env_args names no chunkrl env"),
        ({"env": "x", "tasks": ["a"]}, _ragged, r"episode 1's obs has shape \(4, 2\); every "),
        ({"env": "x", "tasks": ["a"]}, _flat, r"data/demo_1 obs has shape \(4,\)$"),
        (
            {"env": "x", "tasks": ["a"]},
            _far_task,
            "episode 1 has task_index 5, outside its 1 tasks",
        ),
        (
            {"env": "x", "tasks": ["a"]},
            _misnamed_task,
            "episode 1 is of task 'nonsense' but its task_index 0 is 'a'",
        ),
        (
            {"env": "x", "tasks": ["a"]},
            _wide_executed,
            r"episode 1's executed_actions have shape \(4, 5\), its actions \(4, 2\)",
        ),
    ],
)
def test_a_dataset_in_another_layout_is_one_line_naming_the_file(tmp_path, env_args, change, says):
    eps = [_ep(5), _ep(4, seed=1)]
    if change is not None:
        eps[1] = change(eps[1])
    path = tmp_path / "odd.h5"
    write_episodes(path, eps, env_args)
    with pytest.raises(DatasetError, match=f"^dataset {path}:? ?{says}"):
        read_episodes(path)


def test_bc_refuses_a_dataset_of_another_size_than_its_suite_before_the_run(tmp_path):
    from chunkrl.algos import BCConfig, RunConfig, train_bc

    path = tmp_path / "small.h5"  # 3 observation values a step; reach-v3 has 39
    write_episodes(path, [_ep(5), _ep(4, seed=1)], {"env": "metaworld/reach-v3", "tasks": ["a"]})
    cfg = BCConfig(dataset=path, run=RunConfig(run_dir=tmp_path / "run", progress=False))
    with pytest.raises(
        DatasetError, match="obs has 3 values a step, metaworld/reach-v3's observations have 39"
    ):
        train_bc(cfg)
    assert not (tmp_path / "run").exists()


def test_cli_train_on_a_poisoned_dataset_prints_one_error_line(tmp_path, capsys):
    from chunkrl.cli import main

    path = _poisoned(tmp_path)
    code = main(["train", "--dataset", str(path), "--run.run-dir", str(tmp_path / "run")])
    out, err = capsys.readouterr()
    assert code == 2
    assert err.strip().splitlines() == [
        f"error: dataset {path}: demo_1 has non-finite values in actions (first at step 2)"
    ]
    assert not (tmp_path / "run").exists()


def test_normalizer_fit_and_invert():
    obs = torch.randn(100, 3) * 4 + 2
    obs[:, 2] = 1.0  # constant column keeps std 1
    act = torch.randn(100, 2)
    n = Normalizer(3, 2).fit(obs, act)
    z = n.normalize_obs(obs)
    torch.testing.assert_close(z[:, :2].mean(0), torch.zeros(2), atol=1e-5, rtol=0)
    assert n.obs_std[2] == 1.0
    torch.testing.assert_close(n.unnormalize_actions(n.normalize_actions(act)), act)


def test_collected_demos_are_successful_and_capped(mt10_demos):
    eps, meta = read_episodes(mt10_demos)
    assert len(eps) == 30 and meta["max_steps"] == 200
    assert all(e.success and e.length <= 200 for e in eps)
    assert all(np.abs(e.actions).max() <= 1.0 for e in eps)
    assert all(e.seed < 1_000_000 for e in eps)  # disjoint from evaluation seeds
    assert 0.5 < meta["expert"]["reach-v3"]["expert_success"] <= 1.0
    # the stored success is the env's: replaying a demo's actions from its seed succeeds
    from chunkrl.envs import make_env

    for ep in (eps[0], eps[-1]):
        env = make_env(meta["env"], task=ep.task, max_episode_steps=200)
        obs, _ = env.reset(seed=ep.seed)
        np.testing.assert_allclose(obs, ep.obs[0], rtol=0, atol=1e-6)
        steps = [env.step(a) for a in ep.actions]
        env.close()
        assert any(step[4]["success"] for step in steps)
        # robomimic's next_obs: each step's observation after its action, the last one kept
        np.testing.assert_allclose(steps[-1][0], ep.final_obs, rtol=0, atol=1e-6)
        with h5py.File(mt10_demos) as f:
            demo = next(
                g
                for g in f["data"].values()
                if (g.attrs["task"], g.attrs["seed"]) == (ep.task, ep.seed)
            )
            np.testing.assert_array_equal(demo["next_obs/state"][()], ep.next_obs)
        np.testing.assert_array_equal(ep.next_obs[:-1], ep.obs[1:])


def test_reach_expert_aims_the_tcp_unless_run_as_shipped():
    """MetaWorld's reach script parks the TCP 4.5 cm from the goal (success radius 5 cm);
    the fixed expert puts it on the goal, and gets there sooner."""
    from chunkrl.envs import make_env
    from chunkrl.experts import make_expert

    env = make_env("metaworld/mt10", task="reach-v3", terminate_on_success=False)
    parked, first = {}, {}
    for fixes in (True, False):
        expert = make_expert("metaworld/mt10", "reach-v3", fixes=fixes)
        dists, firsts = [], []
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            hit = None
            for t in range(120):
                obs, _, _, _, info = env.step(expert.act(obs))
                if info["success"] and hit is None:
                    hit = t + 1
            assert hit is not None
            firsts.append(hit)
            dists.append(np.linalg.norm(env._env.tcp_center - env._env._target_pos))
        parked[fixes], first[fixes] = max(dists), np.mean(firsts)
    assert parked[True] < 0.02 and 0.04 < parked[False] < 0.05
    assert first[True] < first[False]
    env.close()


def test_noisy_collection_stores_clean_labels_and_what_ran(tmp_path):
    """DART-style demos: the env runs label + noise, the dataset's `actions` stay the expert's
    clean labels for the states visited; the same seed gives the same file."""
    from chunkrl.data.collect import CollectConfig, collect_demos
    from chunkrl.experts import make_expert

    def collect(name, noise):
        out = tmp_path / name
        cfg = CollectConfig(
            env="metaworld/reach-v3", out=out, episodes_per_task=2, action_noise=noise
        )
        collect_demos(cfg)
        return read_episodes(out)

    noisy, meta = collect("noisy.h5", 0.2)
    again, _ = collect("again.h5", 0.2)
    clean, _ = collect("clean.h5", 0.0)
    assert meta["action_noise"] == 0.2 and clean[0].executed_actions is None
    expert = make_expert("metaworld/reach-v3", "reach-v3")
    for ep, twin in zip(noisy, again):
        np.testing.assert_array_equal(ep.executed_actions, twin.executed_actions)
        labels = np.stack([expert.act(o) for o in ep.obs])
        np.testing.assert_allclose(ep.actions, labels, atol=1e-6)
        assert np.abs(ep.executed_actions).max() <= 1.0
        gap = np.abs(ep.executed_actions - ep.actions)
        assert 0.05 < gap.mean() < 0.3  # noise std 0.2, some of it clipped away
    # the noise moved the states: the noisy run did not retrace the clean one
    assert not np.allclose(noisy[0].obs[5:10], clean[0].obs[5:10])
    with pytest.raises(Exception, match="action_noise must be in"):
        CollectConfig(out=tmp_path / "x.h5", action_noise=-0.1).validate()


def test_a_killed_collect_resumes_to_the_demos_an_uninterrupted_one_writes(tmp_path, monkeypatch):
    from dataclasses import replace

    from chunkrl.core import ConfigError
    from chunkrl.data import collect
    from chunkrl.data.collect import CollectConfig, collect_demos, partial_dir

    cfg = CollectConfig(
        env="metaworld/reach-v3",
        out=tmp_path / "through.h5",
        episodes_per_task=4,
        num_workers=0,
        action_noise=0.1,  # the noise stream must continue where it stopped, too
    )
    collect_demos(cfg)
    through, _ = read_episodes(cfg.out)
    monkeypatch.setattr(collect, "SAVE_EVERY_S", 0.0)
    real, calls = collect._attempt, []

    def killed_at_the_third(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(collect, "_attempt", killed_at_the_third)
    out = tmp_path / "killed.h5"
    with pytest.raises(KeyboardInterrupt):
        collect_demos(replace(cfg, out=out))
    assert not out.exists() and (partial_dir(out) / "reach-v3_0.h5").exists()
    monkeypatch.setattr(collect, "_attempt", real)
    with pytest.raises(ConfigError, match="was interrupted .* pass --resume"):
        collect_demos(replace(cfg, out=out))
    with pytest.raises(
        ConfigError, match=r"other settings .*: action_noise \(it had 0.1\), seed \(it had 0\)$"
    ):
        collect_demos(replace(cfg, out=out, resume=True, seed=7, action_noise=0.2))
    from chunkrl.core import DatasetError

    for name, damage in (("reach-v3_0.json", '{"kept": "3"}'), ("settings.json", "[1]")):
        state = partial_dir(out) / name
        kept = state.read_text()
        state.write_text(damage)  # valid JSON of the wrong kind: one line naming the file
        with pytest.raises(DatasetError, match=f"--resume: .*{name} is damaged .*; delete "):
            collect_demos(replace(cfg, out=out, resume=True))
        state.write_text(kept)
    state = partial_dir(out) / "reach-v3_0.json"
    kept = state.read_text()
    record = json.loads(kept)
    state.write_text(json.dumps({**record, "kept": record["kept"] + 5}))  # more than the .h5 has
    with pytest.raises(DatasetError, match=r"reach-v3_0.json names \d+ demos in \d+ attempts"):
        collect_demos(replace(cfg, out=out, resume=True))
    state.write_text(kept)
    collect_demos(replace(cfg, out=out, resume=True))
    resumed, _ = read_episodes(out)
    assert [e.seed for e in resumed] == [e.seed for e in through]
    for a, b in zip(resumed, through):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(
            a.executed_actions, b.executed_actions
        )
    assert not partial_dir(out).exists()
    with pytest.raises(ConfigError, match="--resume: no interrupted collect"):
        collect_demos(replace(cfg, out=tmp_path / "new.h5", resume=True))


def test_a_collect_killed_in_its_worker_pool_resumes_with_other_workers(tmp_path, monkeypatch):
    """reach-v3 split into two shards on two workers, both killed at their third attempt,
    resumed in-process: the shards' seeds and noise come from the saved state."""
    from dataclasses import replace

    from chunkrl.data import collect
    from chunkrl.data.collect import CollectConfig, collect_demos, partial_dir

    cfg = CollectConfig(
        env="metaworld/reach-v3",
        out=tmp_path / "through.h5",
        episodes_per_task=6,
        num_workers=2,
        action_noise=0.1,
    )
    collect_demos(cfg)
    through, _ = read_episodes(cfg.out)
    monkeypatch.setattr(collect, "SAVE_EVERY_S", 0.0)
    real, calls = collect._attempt, []

    def killed_at_the_third(*args):  # each forked worker counts its own calls
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("killed")
        return real(*args)

    monkeypatch.setattr(collect, "_attempt", killed_at_the_third)
    out = tmp_path / "killed.h5"
    with pytest.raises(RuntimeError, match="killed"):
        collect_demos(replace(cfg, out=out))
    assert {p.name for p in partial_dir(out).glob("*.json")} >= {"reach-v3_0.json"}
    monkeypatch.setattr(collect, "_attempt", real)
    collect_demos(replace(cfg, out=out, resume=True, num_workers=0))
    resumed, _ = read_episodes(out)
    assert [e.seed for e in resumed] == [e.seed for e in through] == list(range(6))
    for a, b in zip(resumed, through):
        assert np.array_equal(a.executed_actions, b.executed_actions)
    assert not partial_dir(out).exists() and not list(tmp_path.glob(".*.done"))


def test_two_collects_never_write_into_one_partial_folder(tmp_path):
    from chunkrl.core import ConfigError
    from chunkrl.data import collect
    from chunkrl.data.collect import CollectConfig, collect_demos, partial_dir

    out = tmp_path / "d.h5"
    with collect._lock(partial_dir(out)):  # as a running collect (or its orphaned workers)
        with pytest.raises(ConfigError, match="another collect is writing into"):
            collect_demos(CollectConfig(env="metaworld/reach-v3", out=out, overwrite=True))
    assert not out.exists()


def test_the_shards_of_a_single_task_collect_draw_their_own_noise(tmp_path):
    from chunkrl.data.collect import CollectConfig, collect_demos

    out = tmp_path / "noisy.h5"
    collect_demos(
        CollectConfig(
            env="metaworld/reach-v3", out=out, episodes_per_task=2, num_workers=2, action_noise=0.1
        )
    )
    (a, b), _ = read_episodes(out)  # goal seeds 0 and 1, one from each shard
    n = min(a.length, b.length)
    noise_a = (a.executed_actions - a.actions)[:n]
    noise_b = (b.executed_actions - b.actions)[:n]
    # where neither action was clipped at +-1 the executed one is label + noise exactly
    free = (np.abs(a.executed_actions[:n]) < 1) & (np.abs(b.executed_actions[:n]) < 1)
    assert free.sum() > 20
    assert np.isclose(noise_a, noise_b, atol=1e-4)[free].mean() < 0.05  # one stream: all


def test_a_single_task_collect_gives_the_same_demos_on_any_worker_count(tmp_path):
    """The shards, not the workers, fix a single-task suite's seeds and noise streams."""
    from chunkrl.data.collect import CollectConfig, collect_demos

    runs = []
    for workers in (0, 2):
        out = tmp_path / f"w{workers}.h5"
        collect_demos(
            CollectConfig(
                env="metaworld/reach-v3",
                out=out,
                episodes_per_task=3,
                num_workers=workers,
                action_noise=0.1,
            )
        )
        runs.append(read_episodes(out))
    (a, meta), (b, _) = runs
    assert meta["shards"] == 2 and [e.seed for e in a] == [e.seed for e in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.executed_actions, y.executed_actions)
        np.testing.assert_array_equal(x.obs, y.obs)


def test_a_dataset_read_for_another_suite_stays_a_config_error(mt10_demos):
    """The reader's catch-all for damaged files must not relabel a user's mistake as one."""
    from chunkrl.core import ConfigError

    with pytest.raises(ConfigError, match="collected on metaworld/mt10") as err:
        read_episodes(mt10_demos, env="pusht/pusht")
    assert "corrupt" not in str(err.value)


def test_a_filesystem_without_locks_runs_unlocked(tmp_path, monkeypatch, caplog):
    import errno
    import fcntl

    from chunkrl.core.io import lock_folder

    def no_locks(*args):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    lock_folder(tmp_path / "f", "busy").close()
    assert "takes no locks" in caplog.text


def test_collect_seeds_stay_below_the_evaluation_seeds_with_shards(tmp_path):
    """Shard 0 of 2 tries seeds seed, seed + 2, ...: 3 episodes x 4 attempts reach seed + 22."""
    from chunkrl.core import ConfigError
    from chunkrl.data.collect import CollectConfig

    cfg = dict(env="pusht/pusht", out=tmp_path / "d.h5", episodes_per_task=5, shards=2)
    CollectConfig(**cfg, seed=999_977).validate()  # up to 999 999
    with pytest.raises(ConfigError, match="seed range up to 1000001 overlaps evaluation seeds"):
        CollectConfig(**cfg, seed=999_979).validate()
    # a multi-task suite runs each task as one shard whatever --shards: seeds seed .. seed + 3
    mt10 = dict(env="metaworld/mt10", out=tmp_path / "m.h5", episodes_per_task=1, shards=2)
    CollectConfig(**mt10, seed=999_995).validate()  # up to 999 998 (it said 1 000 001)


def test_collect_if_missing_collects_once(tmp_path):
    from chunkrl.data.collect import collect_if_missing

    out = tmp_path / "d.h5"
    assert collect_if_missing(out, env="metaworld/reach-v3", episodes_per_task=1) == out
    before = out.stat().st_mtime_ns
    collect_if_missing(out, env="metaworld/reach-v3", episodes_per_task=1)  # there: kept
    assert out.stat().st_mtime_ns == before and len(read_episodes(out)[0]) == 1


def test_a_format_1_file_reads_as_its_rewrite_in_this_format(tmp_path):
    from pathlib import Path

    DEMOS = Path(__file__).parent / "data" / "mt10_2.h5"  # one `obs` dataset a demo: format 1
    with h5py.File(DEMOS) as f:
        assert f["data"].attrs["chunkrl_version"] == 1 and isinstance(
            f["data/demo_0/obs"], h5py.Dataset
        )
    old, meta = read_episodes(DEMOS)
    write_episodes(tmp_path / "v2.h5", old, {k: v for k, v in meta.items() if k != "num_episodes"})
    new, _ = read_episodes(tmp_path / "v2.h5")
    for a, b in zip(old, new, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        assert (a.task, a.task_index, a.seed, a.success) == (
            b.task,
            b.task_index,
            b.seed,
            b.success,
        )


def _robomimic_file(path, demos=2, T=6):
    """A robomimic file as another tool writes it: obs/<key> datasets, robomimic's env_args,
    num_samples only, a mask/ split and a group that is no demo."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Reach", "type": 2, "env_kwargs": {}})
        for i in range(demos):
            g = data.create_group(f"demo_{i}")
            g["obs/robot"] = rng.standard_normal((T, 30))
            g["obs/goal"] = rng.standard_normal((T, 3, 3))  # flattened beside robot's
            g["actions"] = rng.uniform(-1, 1, (T, 4))
            g["rewards"], g["dones"] = np.zeros(T), np.eye(T)[-1]
            g["states"] = np.zeros((T, 5))
            g.attrs["num_samples"] = T
        data.create_group("extra_info")
        f["mask/train"] = np.array([b"demo_0"])
    return path


def test_a_robomimic_file_from_elsewhere_is_read_for_a_named_suite(tmp_path, caplog):
    from chunkrl.cli import main
    from chunkrl.data import UNKNOWN_SEED

    path = _robomimic_file(tmp_path / "other.h5")
    with pytest.raises(DatasetError, match="env_args names no chunkrl env .* --env <suite>"):
        read_episodes(path)
    episodes, meta = read_episodes(path, env="metaworld/reach-v3")
    assert meta["env"] == "metaworld/reach-v3" and meta["tasks"] == ["reach-v3"]
    assert "mask/ filter keys ['train'] not applied" in caplog.text
    assert "groups ['extra_info'] are not demo_<i>" in caplog.text
    assert "demo members ['states'] are not read" in caplog.text
    with h5py.File(path) as f:
        obs = np.concatenate(
            [f["data/demo_1/obs/goal"][()].reshape(6, 9), f["data/demo_1/obs/robot"]], 1
        )
    np.testing.assert_array_equal(episodes[1].obs, obs)  # keys in name order
    ep = episodes[1]
    assert (ep.task, ep.task_index, ep.seed, ep.success) == ("reach-v3", 0, UNKNOWN_SEED, True)
    out = tmp_path / "ours.h5"
    args = ["export", "--dataset", str(path), "--env", "metaworld/reach-v3", "--format", "hdf5"]
    assert main([*args, "--out", str(out)]) == 0
    assert len(read_episodes(out)[0]) == 2
    with h5py.File(out) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
    assert (env_args["env_name"], env_args["env_kwargs"]) == ("chunkrl/metaworld-reach-v3", {})
    assert env_args["source_env_args"]["env_name"] == "Reach"  # the file's own, kept aside
    with h5py.File(path, "r+") as f:  # its next_obs, whatever it holds: the last row is taken
        for k in ("goal", "robot"):
            f[f"data/demo_1/next_obs/{k}"] = f[f"data/demo_1/obs/{k}"][()][::-1]
    final = read_episodes(path, env="metaworld/reach-v3")[0][1].final_obs
    np.testing.assert_array_equal(final, obs[0])
    with h5py.File(path, "r+") as f:  # a file that records no env_args at all: the same
        del f["data"].attrs["env_args"]
    with pytest.raises(DatasetError, match=r"other.h5 \(no env_args\) names no chunkrl env"):
        read_episodes(path)
    np.testing.assert_array_equal(read_episodes(path, env="metaworld/reach-v3")[0][1].obs, obs)
    with h5py.File(path, "r+") as f:
        del f["data/demo_1/obs/goal"]
        f["data/demo_1/obs/goal"] = np.zeros((5, 9))
    with pytest.raises(DatasetError, match=r"data/demo_1/obs datasets \['goal', 'robot'\] differ"):
        read_episodes(path, env="metaworld/reach-v3")
    with h5py.File(path, "r+") as f:  # a camera: named, not flattened into the state
        f["data/demo_0/obs/agentview_image"] = np.zeros((6, 8, 8, 3), np.uint8)
    with pytest.raises(DatasetError, match="obs/agentview_image holds image frames .* not supp"):
        read_episodes(path, env="metaworld/reach-v3")


def _edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f["data"])
    return path


def _actions_as(values):
    """An edit that gives demo_1 these actions (another writer's dtype)."""

    def put(d):
        shape = d["demo_1/actions"].shape
        del d["demo_1/actions"]
        d["demo_1/actions"] = np.broadcast_to(values, shape)

    return put


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (lambda d: d.attrs.__setitem__("env_args", "[1, 2]"), "env_args is not a JSON object"),
        (lambda d: d["demo_1"].attrs.__setitem__("success", "False"), "success 'False' is not"),
        (lambda d: d["demo_1/dones"].__setitem__(0, np.nan), "non-finite values in dones"),
        (lambda d: d["demo_1/dones"].__setitem__(0, 0.5), "demo_1 dones must be 0 or 1"),
        (_actions_as(np.float64(1e39)), "values beyond float32's range in actions"),
        (_actions_as(np.complex64(1 + 1j)), "demo_1 actions has non-numeric dtype complex64"),
        (lambda d: d.move("demo_1", "demo_9") or d.create_group("demo_1"), "data/demo_1 is inc"),
        (lambda d: d["demo_1"].attrs.__setitem__("seed", "x"), "demo_1 seed 'x' is not an int"),
        (lambda d: d["demo_1"].attrs.__setitem__("success", [1, 0]), r"success array\(\[1, 0\]"),
        (lambda d: d.move("demo_1", "demo_9") or d.create_dataset("demo_1", data=[1]), "not a gr"),
        (lambda d: d["demo_1"].attrs.__setitem__("success", True), "--none--"),
    ],
)
def test_odd_attributes_and_arrays_are_one_line_naming_the_demo(tmp_path, edit, says):
    path = tmp_path / "d.h5"
    write_episodes(path, [_ep(5), _ep(4, seed=1)], {"env": "x", "tasks": ["a"]})
    if "dones" in says:  # a float dones array (other writers), so that it can hold a NaN
        with h5py.File(path, "r+") as f:
            del f["data/demo_1/dones"]
            f["data/demo_1/dones"] = np.zeros(4)
    _edit(path, edit)
    if says == "--none--":  # a bool attr of h5py's own kind reads
        assert read_episodes(path)[0][1].success
        return
    with pytest.raises(DatasetError, match=f"^dataset {path}: .*{says}"):
        read_episodes(path)


def test_an_empty_demo_and_text_actions_are_refused_and_bytes_task_names_read(tmp_path):
    path = tmp_path / "d.h5"
    write_episodes(path, [_ep(5), _ep(4, seed=1)], {"env": "x", "tasks": ["a"]})
    _edit(path, lambda d: d["demo_0"].attrs.__setitem__("task", np.bytes_(b"a")))
    assert read_episodes(path)[0][0].task == "a"
    empty = _ep(1, seed=1)
    empty.obs, empty.actions, empty.rewards, empty.dones = (
        x[:0] for x in (empty.obs, empty.actions, empty.rewards, empty.dones)
    )
    write_episodes(path, [_ep(5), empty], {"env": "x", "tasks": ["a"]})
    with pytest.raises(DatasetError, match="data/demo_1 has no steps"):
        read_episodes(path)
    write_episodes(path, [_ep(5)], {"env": "x", "tasks": ["a"]})

    def text_actions(d):
        del d["demo_0/actions"]
        d["demo_0/actions"] = np.array([[b"x", b"y"]] * 5)

    _edit(path, text_actions)
    with pytest.raises(DatasetError, match="demo_0 actions has non-numeric dtype"):
        read_episodes(path)


def test_bc_on_a_dataset_of_an_unknown_suite_names_the_file_and_field(tmp_path):
    from chunkrl.algos import BCConfig, RunConfig, train_bc

    path = tmp_path / "other.h5"
    write_episodes(path, [_ep(5)], {"env": "robosuite/Lift", "tasks": ["a"]})
    cfg = BCConfig(dataset=path, run=RunConfig(run_dir=tmp_path / "run", progress=False))
    with pytest.raises(
        DatasetError, match=f"^dataset {path}: env_args.env 'robosuite/Lift': unknown env"
    ):
        train_bc(cfg)


def test_a_collect_worker_that_dies_is_one_line_that_says_how_to_resume(
    tmp_path, monkeypatch, capsys
):
    """A worker killed (SIGKILL: out of memory, say) mid-collect: one line naming it, and the
    demos saved so far are what `--resume` starts from."""
    import signal

    from chunkrl.cli import main
    from chunkrl.data import collect

    monkeypatch.setattr(collect, "SAVE_EVERY_S", 0.0)
    real, calls = collect._attempt, []

    def killed_at_the_third(*args):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args)

    monkeypatch.setattr(collect, "_attempt", killed_at_the_third)
    out = tmp_path / "d.h5"
    args = ["collect", "--env", "metaworld/reach-v3", "--episodes-per-task", "6"]
    assert main([*args, "--num-workers", "2", "--out", str(out)]) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if x.startswith("error:")]
    died = r"error: job worker \(pid \d+\) died \(SIGKILL\); .* rerun with --resume"
    assert len(errors) == 1 and re.fullmatch(died, errors[0])
    monkeypatch.setattr(collect, "_attempt", real)
    assert main([*args, "--num-workers", "0", "--out", str(out), "--resume"]) == 0
    assert [e.seed for e in read_episodes(out)[0]] == list(range(6))


def test_next_obs_must_follow_obs(tmp_path):
    """next_obs (robomimic's) is obs one step on, then the episode's last observation; a file
    where it is not is refused, naming the step; without it an episode has no final_obs."""
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((5, 3)).astype(np.float32)
    ep = Episode(
        obs=obs,
        actions=rng.standard_normal((5, 2)).astype(np.float32),
        rewards=np.zeros(5, np.float32),
        dones=np.eye(5)[-1].astype(bool),
        task="a",
        task_index=0,
        seed=3,
        success=True,
        final_obs=np.full(3, 7.0, np.float32),
    )
    path = tmp_path / "d.h5"
    write_episodes(path, [ep, replace(ep, final_obs=None)], {"env": "x/y", "tasks": ["a"]})
    (back, none), _ = read_episodes(path)
    np.testing.assert_array_equal(back.final_obs, ep.final_obs)
    assert none.final_obs is None and none.next_obs is None
    with h5py.File(path, "r+") as f:
        f["data/demo_0/next_obs/state"][2] += 1.0
    with pytest.raises(DatasetError, match=r"demo_0 next_obs\[2\] is not obs\[3\]"):
        read_episodes(path)
