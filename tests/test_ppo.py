"""`finetune` end to end on real MetaWorld: resume, checkpoint independence, learning, schedules,
bad inputs, a non-finite loss, presets. The parts on their own: tests/test_rl_parts.py; bit
for bit against the pre-refactor code: tests/test_invariance.py."""

import json
import os
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from chunkrl.algos import PPO_PRESETS, BCConfig, PPOConfig, RunConfig, finetune, train_bc
from chunkrl.algos.bc import BCEvalConfig, BCOptimConfig, BCPolicyConfig
from chunkrl.algos.ppo_config import (
    PPOCoreConfig,
    PPOEvalConfig,
    SelfBCConfig,
    StartsConfig,
    TrainEnvConfig,
)
from chunkrl.algos.ppo_setup import _train_env_fns
from chunkrl.core import ConfigError, TrainingError
from chunkrl.core.io import load_tensors, save_tensors
from chunkrl.eval import evaluate
from chunkrl.policies import ActorCritic, load_policy


def _bc(demos, run_dir, steps=150):
    """A small, briefly trained BC policy (a weak start for RL); returns its path."""
    cfg = BCConfig(
        dataset=demos,
        run=RunConfig(run_dir=run_dir, progress=False),
        policy=BCPolicyConfig(hidden=(64, 64)),
        optim=BCOptimConfig(steps=steps, batch_size=64),
        eval=BCEvalConfig(episodes=0),
    )
    return train_bc(cfg)["policy"]


@pytest.fixture(scope="module")
def weak_bc(mt10_demos, tmp_path_factory):
    return _bc(mt10_demos, tmp_path_factory.mktemp("bc") / "bc")


def _ppo(init, run_dir, **groups) -> PPOConfig:
    """A short reach-only run (uniform sampling, no goal replay); `groups` override fields
    group by group: `_ppo(p, d, ppo={"steps": 2000}, run={"checkpoint_every": 3})`."""
    cfg = PPOConfig(
        init=init,
        run=RunConfig(run_dir=run_dir, num_workers=0, checkpoint_every=2, progress=False),
        env=TrainEnvConfig(tasks=("reach-v3",), envs_per_task=2, task_sampling="uniform"),
        ppo=PPOCoreConfig(steps=1_000, rollout_chunks=8, minibatch_size=32, warmup_steps=500),
        bc=SelfBCConfig(batch_size=64),
        starts=StartsConfig(goal_replay=0.0),
        eval=PPOEvalConfig(every=0, final_episodes=0, max_episode_steps=100),
    )
    for group, fields in groups.items():
        cfg = replace(cfg, **{group: replace(getattr(cfg, group), **fields)})
    return cfg


def _same_weights(a, b) -> None:
    ta, tb = load_tensors(a)[0], load_tensors(b)[0]
    assert ta.keys() == tb.keys()
    for key in ta:
        torch.testing.assert_close(ta[key], tb[key], rtol=0, atol=0)


@pytest.mark.slow
def test_resumed_run_is_bit_identical_when_halted_at_a_re_division(weak_bc, tmp_path):
    """Adaptive sampling re-divides the envs every 2 iterations, the checkpoint falls there;
    goal replay and demo starts go through the pool's auto-resets."""
    groups = dict(
        env={
            "tasks": ("reach-v3", "drawer-close-v3"),
            "task_sampling": "adaptive",
            "max_envs_per_task": 3,
            "reschedule_every": 2,
            "episode_steps": 16,  # episodes end (and are counted) between re-divisions
        },
        run={"num_workers": 2},
        ppo={"steps": 1_500, "rollout_chunks": 4},
        bc={"extra_steps": 2},
        starts={"goal_replay": 0.5, "demo_starts": 0.3, "demo_start_stride": 3},
    )
    a = finetune(_ppo(weak_bc, tmp_path / "a", **groups))
    assert finetune(_ppo(weak_bc, tmp_path / "b", **groups), halt_at=2)["halted_at"] == 2
    b = finetune(
        _ppo(
            weak_bc,
            tmp_path / "b",
            run={"num_workers": 2, "resume": True},
            **{k: v for k, v in groups.items() if k != "run"},
        )
    )
    assert a["env_steps"] == b["env_steps"]
    _same_weights(a["policy"], b["policy"])
    resumed = load_tensors(tmp_path / "b/checkpoints/last_state.safetensors")[1]
    assert len(resumed["sim"]["ratios"]) == b["iterations"] == a["iterations"]  # the whole run's
    meta = load_tensors(tmp_path / "a/checkpoints/last_state.safetensors")[1]
    assert all(x is not None for x in meta["scheduler"]["success"])  # both tasks measured
    assert meta["starts"]["FailedGoalReplay"]["counters"][0] >= 1  # failed goals replayed
    assert meta["starts"]["DemoStartCurriculum"]["starts"] >= 1
    admitted, rejected, *_ = load_tensors(tmp_path / "a/checkpoints/last_state.safetensors")[0][
        "extra.buffer.counters"
    ].tolist()
    assert admitted + rejected >= 5  # the buffer judged episodes


@pytest.mark.parametrize("sampling", ["uniform", "adaptive"])
def test_how_often_a_run_checkpoints_does_not_change_what_it_learns(weak_bc, tmp_path, sampling):
    env = {"episode_steps": 60, "task_sampling": sampling, "max_envs_per_task": 3}
    kw = dict(env={**env, "reschedule_every": 3}, starts={"goal_replay": 0.5})
    often = finetune(_ppo(weak_bc, tmp_path / "a", run={"checkpoint_every": 1}, **kw))
    rarely = finetune(_ppo(weak_bc, tmp_path / "b", run={"checkpoint_every": 5}, **kw))
    _same_weights(often["policy"], rarely["policy"])


def test_resume_takes_the_demos_however_spelled(weak_bc, mt10_demos, tmp_path, monkeypatch):
    finetune(_ppo(weak_bc, tmp_path / "a", bc={"demos": mt10_demos}), halt_at=2)
    monkeypatch.chdir(tmp_path)
    relative = Path(os.path.relpath(mt10_demos, tmp_path))
    resumed = _ppo(weak_bc, Path("a"), bc={"demos": relative}, run={"resume": True})
    assert finetune(resumed)["env_steps"] >= 1_000


def test_resume_checks_the_demos_only_where_the_run_reads_them(weak_bc, mt10_demos, tmp_path):
    demos = tmp_path / "demos.h5"
    for bc_on, run_dir in ((True, "on"), (False, "off")):
        shutil.copy(mt10_demos, demos)
        bc = {"demos": demos, "enabled": bc_on}
        finetune(_ppo(weak_bc, tmp_path / run_dir, bc=bc), halt_at=2)
        with open(demos, "ab") as f:  # the demos change under the halted run
            f.write(b"\0")
        resumed = _ppo(weak_bc, tmp_path / run_dir, bc=bc, run={"resume": True})
        if bc_on:
            with pytest.raises(ConfigError, match="--run.resume: bc.demos changed since"):
                finetune(resumed)
        else:  # neither self-BC nor demo starts: the file is never read
            state = tmp_path / run_dir / "checkpoints/last_state.safetensors"
            tensors, meta = load_tensors(state)  # as a run of older code hashed it anyway
            save_tensors(state, tensors, {**meta, "input_digests": {"bc.demos": "0" * 64}})
            assert finetune(resumed)["env_steps"] >= 1_000


def test_value_task_heads_need_a_task_one_hot(tmp_path):
    from chunkrl.policies import save_policy
    from chunkrl.policies.mlp import MLPChunkPolicy, MLPPolicyConfig

    single = MLPPolicyConfig(
        obs_dim=39,
        action_dim=4,
        chunk_size=4,
        hidden=(16,),
        tasks=("reach-v3",),
        env="metaworld/reach-v3",
    )  # a one-task suite: 39-d observations, no one-hot
    save_policy(MLPChunkPolicy(single), tmp_path / "single.safetensors")
    off = {"enabled": False}
    cfg = _ppo(tmp_path / "single.safetensors", tmp_path / "a", bc=off, env={"name": ""})
    cfg = replace(cfg, env=replace(cfg.env, tasks=()))
    assert finetune(cfg)["env_steps"] >= 1_000  # one task: one value head, not one per task
    assert not load_policy(tmp_path / "a/policy.safetensors").value_task_heads
    again = replace(
        cfg, init=tmp_path / "a/policy.safetensors", run=replace(cfg.run, run_dir=tmp_path / "a2")
    )
    assert finetune(again)["env_steps"] >= 1_000  # from the fine-tuned file, flags as they were
    older = ActorCritic(MLPChunkPolicy(single), value_task_heads=True)  # files before the change
    save_policy(older, tmp_path / "older.safetensors")
    from_older = replace(
        again, init=tmp_path / "older.safetensors", run=replace(cfg.run, run_dir=tmp_path / "a3")
    )
    assert finetune(from_older)["env_steps"] >= 1_000
    two = replace(single, tasks=("reach-v3", "push-v3"))  # on the suite's 39-d observations
    save_policy(MLPChunkPolicy(two), tmp_path / "two.safetensors")
    bare = _ppo(tmp_path / "two.safetensors", tmp_path / "b", bc=off)
    with pytest.raises(ConfigError, match="do not end with a one-hot .* --ppo.no-value-task"):
        finetune(bare)


def test_resume_between_re_divisions_restarts_the_interrupted_episodes(
    weak_bc, tmp_path, monkeypatch
):
    """Uniform sampling never re-divides: a resumed run starts the episodes that were
    running at the checkpoint again, on the same goals, and runs to the same budget."""
    from chunkrl.envs import metaworld

    kw = dict(env={"episode_steps": 60}, starts={"goal_replay": 0.5})
    finetune(_ppo(weak_bc, tmp_path / "b", **kw), halt_at=2)
    saved = load_tensors(tmp_path / "b/checkpoints/last_state.safetensors")[1]["collector"]
    seeds = []
    original = metaworld.MetaWorldEnv.reset

    def reset(self, *, seed=None, options=None):
        seeds.append(seed)
        return original(self, seed=seed, options=options)

    monkeypatch.setattr(metaworld.MetaWorldEnv, "reset", reset)
    b = finetune(_ppo(weak_bc, tmp_path / "b", run={"resume": True}, **kw))
    # after the throughput probe (goals 0 and 1, and the envs' own draws when its episodes
    # end) the first resets are the interrupted episodes, on their goals
    run_resets = [s for s in seeds if s not in (None, 0, 1)]
    assert run_resets[:2] == [s[0] for s in saved["now"]]
    assert b["env_steps"] >= 1_000
    # the restore path is deterministic: another run halted there and resumed ends on the
    # same weights
    monkeypatch.setattr(metaworld.MetaWorldEnv, "reset", original)
    finetune(_ppo(weak_bc, tmp_path / "c", **kw), halt_at=2)
    c = finetune(_ppo(weak_bc, tmp_path / "c", run={"resume": True}, **kw))
    _same_weights(b["policy"], c["policy"])


@pytest.mark.slow
def test_ppo_with_self_bc_improves_weak_policy(weak_bc, tmp_path):
    """reach-v3 (the task BC finds hardest) from a 150-update BC policy: deterministic
    success on 20 held-out goals must rise within 40 k env steps (measured: 0.15 -> 0.40).
    Every setting the result depends on is pinned here, not inherited from the defaults."""

    def success(path):
        res = evaluate(
            load_policy(path),
            "metaworld/mt10",
            20,
            tasks=["reach-v3"],
            num_workers=0,
            max_episode_steps=150,
            progress=False,
        )
        return np.mean([x.success for x in res])

    cfg = _ppo(
        weak_bc,
        tmp_path / "p",
        run={"num_workers": 2, "checkpoint_every": 100},
        env={
            "envs_per_task": 8,
            "episode_steps": 150,
            "reward": replace(PPOConfig().env.reward, mode="sparse", scale=1.0, success_bonus=0.0),
        },
        ppo={
            "steps": 40_000,
            "rollout_chunks": 32,
            "minibatch_size": 64,
            "actor_lr": 3e-4,
            "critic_lr": 1e-3,
            "anneal_lr": False,
            "value_clip": 0.2,
            "warmup_steps": 40_000,
            "value_task_heads": False,
            "epochs": 4,
            "clip": 0.2,
            "gamma": 0.99,
            "gae_lambda": 0.95,
            "init_log_std": -1.0,
            "max_grad_norm": 0.5,
            "vf_coef": 0.5,
            "ent_coef": 0.0,
            "kl_coef": 0.0,
            "target_kl": None,
            "trainable": "all",
            "chunk": None,
        },
        bc={
            "coef": 0.1,
            "extra_steps": 0,
            "batch_size": 256,
            "grow": True,
            "capacity": 600_000,
            "length_limit": None,
            "enabled": True,
        },
        starts={"goal_replay": 0.0, "demo_starts": 0.0},
    )
    s0, s1 = success(weak_bc), success(finetune(cfg)["policy"])
    assert s1 >= s0 + 0.15, (s0, s1)


def test_annealed_learning_rates_fall_linearly_to_zero(weak_bc, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    r = finetune(_ppo(weak_bc, tmp_path / "lr", ppo={"anneal_lr": True, "actor_lr": 2e-4}))
    acc = EventAccumulator(str(tmp_path / "lr/tb"), size_guidance={"scalars": 0})
    acc.Reload()
    points = [(e.step, e.value) for e in acc.Scalars("schedule/actor_lr")]
    assert len(points) >= 3
    # set before each iteration's rollout from the env steps done so far
    steps = [0] + [s for s, _ in points[:-1]]
    for (_, lr), before in zip(points, steps):
        assert lr == pytest.approx(2e-4 * max(0.0, 1 - before / 1_000), rel=1e-5)
    assert points[-1][1] < points[0][1] <= 2e-4 and r["env_steps"] >= 1_000
    # MetaWorld's reward has no stages: no constant-0 stage curve beside the return
    tags = acc.Tags()["scalars"]
    assert "train/episode_return" in tags and "train/max_stage" not in tags


def test_ppo_bad_inputs_write_nothing(weak_bc, tmp_path):
    bad = [
        ({"ppo": {"actor_lr": 0.0}}, "ppo.actor_lr must be a finite number > 0"),
        ({"ppo": {"critic_lr": float("inf")}}, "ppo.critic_lr must be a finite number > 0"),
        ({"ppo": {"chunk": 5}}, "ppo.chunk 5 exceeds the policy's chunk size 4"),
        ({"env": {"tasks": ("reach-v2",)}}, "not in metaworld/mt10"),
        ({"env": {"episode_steps": 0}}, "env.episode_steps must be >= 1"),
        ({"starts": {"goal_replay": 1.5}}, r"starts.goal_replay must be in \[0, 1\]"),
        ({"env": {"task_sampling": "adaptive", "max_envs_per_task": 1}}, "max_envs_per_task"),
        ({"ppo": {"vf_coef": float("nan")}}, "ppo.vf_coef must be >= 0, got nan"),
        ({"bc": {"coef": -0.1}}, "bc.coef must be >= 0"),
        ({"bc": {"length_limit": 0}}, "bc.length_limit must be >= 1"),
        ({"ppo": {"init_log_std": float("inf")}}, r"ppo.init_log_std must be in \[-5.0, 1.0\]"),
        ({"ppo": {"init_log_std": 100.0}}, r"ppo.init_log_std must be in \[-5.0, 1.0\], got 100"),
        ({"bc": {"max_demos_per_task": 0}}, "bc.max_demos_per_task must be >= 1, got 0"),
        ({"env": {"tasks": ("reach-v3", "reach-v3")}}, "env.tasks names reach-v3 more than once"),
        ({"eval": {"every": 1000, "episodes": 0}}, "eval.episodes is 0 with eval.every 1000"),
    ]
    for groups, message in bad:
        with pytest.raises(ConfigError, match=message):
            finetune(_ppo(weak_bc, tmp_path / "x", **groups))
    assert not (tmp_path / "x").exists()


def test_inputs_that_do_not_fit_together_are_refused_before_anything_is_written(
    weak_bc, mt10_demos, tmp_path
):
    from chunkrl.data import read_episodes, write_episodes

    bad = [
        ({"env": {"name": "metaworld/reach-v3"}}, "49-d observations but metaworld/reach-v3"),
        ({"bc": {"capacity": 10}}, "bc.capacity 10 is below the"),
    ]
    episodes, meta = read_episodes(mt10_demos)
    reach_only = tmp_path / "reach.h5"
    write_episodes(reach_only, [e for e in episodes if e.task == "reach-v3"], meta)
    bad.append(({"env": {"tasks": ("push-v3",)}, "bc": {"demos": reach_only}}, "no demos of push"))
    for groups, message in bad:
        with pytest.raises(ConfigError, match=message):
            finetune(_ppo(weak_bc, tmp_path / "x", **groups))
    assert not (tmp_path / "x").exists()


def test_a_frozen_family_trains_only_its_heads(weak_bc, tmp_path, monkeypatch):
    """`--ppo.trainable heads` (a pretrained backbone kept as it is): the policy's weights
    come out exactly as they went in, the log-std and value head move."""
    import chunkrl.algos.ppo as ppo

    real, first = ppo.ppo_update, {}

    def recording(ac, *args, **kw):  # the value head as built, before any update
        first.setdefault("value", {k: v.clone() for k, v in ac.value_head.state_dict().items()})
        return real(ac, *args, **kw)

    monkeypatch.setattr(ppo, "ppo_update", recording)
    r = finetune(_ppo(weak_bc, tmp_path / "h", ppo={"trainable": "heads", "steps": 400}))
    before, after = load_tensors(weak_bc)[0], load_tensors(r["policy"])[0]
    for key, value in before.items():
        torch.testing.assert_close(after[f"policy.{key}"], value, rtol=0, atol=0)
    assert not torch.all(after["gaussian.log_std"] == -1.0)
    moved = [not torch.equal(after[f"value_head.{k}"], v) for k, v in first["value"].items()]
    assert moved and all(moved)


def test_training_envs_get_the_configured_reward_and_episode_limit():
    cfg = _ppo("unused", "unused", env={"episode_steps": 20, "envs_per_task": 1})
    env = _train_env_fns(cfg, "metaworld/mt10", ["reach-v3"])[0]()
    try:
        env.reset(seed=0)
        rewards, steps = [], 0
        while True:
            _, r, term, trunc, info = env.step(np.zeros(4, np.float32))
            rewards.append(r)
            steps += 1
            if term or trunc:
                break
        assert trunc and steps == 20  # the training limit, not the evaluation one
        # MetaWorld's dense reward (0-10 a step) times 0.01, no bonus without a success
        dense = info["dense_reward"]
        assert rewards[-1] == pytest.approx(0.01 * dense) and 0 < max(rewards) < 0.1
    finally:
        env.close()


def test_a_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(
    weak_bc, tmp_path, monkeypatch
):
    import chunkrl.algos.ppo as ppo

    calls = {"n": 0}
    real = ppo.ppo_update

    def poisoned(*args, **kw):
        calls["n"] += 1
        stats = real(*args, **kw)
        return {**stats, "loss/policy": float("nan")} if calls["n"] == 4 else stats

    monkeypatch.setattr(ppo, "ppo_update", poisoned)
    # iteration 4 is due a checkpoint: the check must come before it is written
    with pytest.raises(TrainingError, match=r"non-finite loss/policy at iteration 4 .*last good"):
        finetune(_ppo(weak_bc, tmp_path / "n", run={"checkpoint_every": 2}))
    meta = load_tensors(tmp_path / "n/checkpoints/last_state.safetensors")[1]
    assert meta["iteration"] == 2  # written before the bad update, never after it
    assert not (tmp_path / "n/policy.safetensors").exists()
    assert not list((tmp_path / "n/checkpoints").glob("*4*"))


def test_a_loss_that_blows_up_mid_update_takes_no_step_and_stops_the_run(
    weak_bc, tmp_path, monkeypatch
):
    """An exploding likelihood ratio makes one minibatch's loss infinite: that minibatch takes
    no optimiser step (stepping would turn every weight into NaN and the next minibatch would
    fail deep in torch.distributions), and the run stops in one line."""
    import chunkrl.algos.ppo_update as upd

    calls = {"n": 0}
    real = upd.ppo_losses

    def exploding(*args, **kw):
        calls["n"] += 1
        out = real(*args, **kw)
        return {**out, "policy": out["policy"] * float("inf")} if calls["n"] == 5 else out

    monkeypatch.setattr(upd, "ppo_losses", exploding)
    with pytest.raises(TrainingError, match=r"non-finite loss/total at iteration \d .*last good"):
        finetune(_ppo(weak_bc, tmp_path / "x", run={"checkpoint_every": 1}))
    tensors, meta = load_tensors(tmp_path / "x/checkpoints/last_state.safetensors")
    weights = [v for k, v in tensors.items() if k.startswith("module.policy.")]
    assert weights and all(torch.isfinite(w).all() for w in weights)
    assert meta["iteration"] >= 1 and not (tmp_path / "x/policy.safetensors").exists()


def test_weights_that_diverge_stop_the_run_in_one_line_before_the_next_rollout(weak_bc, tmp_path):
    """actor lr 1e10: finite losses, then weights or outputs overflow; the run stops with the
    lifecycle's line (not a torch.distributions error in the next rollout)."""
    cfg = _ppo(
        weak_bc, tmp_path / "d", ppo={"actor_lr": 1e10, "anneal_lr": False, "warmup_steps": 0}
    )
    with pytest.raises(
        TrainingError, match=r"^non-finite .* at iteration (\d+) of .*last good"
    ) as e:
        finetune(cfg)
    failed = int(re.search(r"at iteration (\d+)", str(e.value)).group(1))
    assert not (tmp_path / "d/policy.safetensors").exists()
    state = tmp_path / "d/checkpoints/last_state.safetensors"
    if state.exists():  # every 2 iterations: none if it failed before the second
        tensors, meta = load_tensors(state)
        assert meta["iteration"] < failed
        assert all(torch.isfinite(v).all() for k, v in tensors.items() if k.startswith("module."))
    else:
        assert failed < 2


def _changed(preset) -> dict:
    from dataclasses import asdict

    from chunkrl.algos.run_dir import _flatten

    base, mine = _flatten(asdict(PPOConfig())), _flatten(asdict(preset))
    return {k: v for k, v in mine.items() if v != base[k]}


def test_presets_are_configs_that_differ_only_where_a_result_needs_it():
    assert PPO_PRESETS["mt10-500k"] == PPOConfig()  # the defaults are the 500 k recipe
    for preset in PPO_PRESETS.values():
        preset.validate()
    assert _changed(PPO_PRESETS["mt10-1m"]) == {
        "ppo.steps": 1_000_000,
        "ppo.value_clip": 0.2,
        "starts.goal_replay": 0.0,
    }
    assert _changed(PPO_PRESETS["low-data"]) == {
        "ppo.anneal_lr": False,
        "ppo.value_clip": 0.2,
        "bc.length_limit": 200,
        "starts.goal_replay": 0.0,
        "starts.demo_starts": 0.5,
    }
    # the ACT-RL presets as the README's table gives them
    shared = {
        "env.task_sampling": "uniform",
        "env.episode_steps": 400,
        "env.reward.scale": 0.0125,
        "ppo.minibatch_size": 64,
        "ppo.gamma": 0.995,
        "ppo.clip": 0.1,
        "ppo.warmup_steps": 0,
        "ppo.init_log_std": -4.0,
        "ppo.value_task_heads": False,
        "ppo.kl_coef": 1e-4,
        "ppo.kl_decay": 0.995,
        "bc.enabled": False,
        "starts.goal_replay": 0.0,
        "eval.max_episode_steps": 400,
    }
    frozen = {**shared, "ppo.steps": 1_000_000, "ppo.actor_lr": 3e-5, "ppo.trainable": "heads"}
    assert _changed(PPO_PRESETS["aloha-chunk"]) == {
        **frozen,
        "ppo.chunk": 8,
        "ppo.rollout_chunks": 64,
    }
    assert _changed(PPO_PRESETS["aloha-action"]) == {
        **frozen,
        "ppo.chunk": 1,
        "ppo.rollout_chunks": 512,
    }
    assert _changed(PPO_PRESETS["aloha-residual"]) == {
        **shared,
        "ppo.steps": 2_000_000,
        "ppo.chunk": 20,
        "ppo.rollout_chunks": 26,
        "ppo.trainable": "residual",
    }
    assert PPOConfig().env.reward.success_bonus == 10.0 and PPOConfig().ppo.actor_lr == 1e-4


def test_cli_presets_and_flags_on_top(capsys):
    from chunkrl.cli import _parse, main

    cfg = _parse("finetune", PPOConfig, PPO_PRESETS, ["--preset", "mt10-1m", "--run.seed", "3"])
    assert cfg.ppo.steps == 1_000_000 and cfg.run.seed == 3
    assert PPO_PRESETS["mt10-1m"].run.seed == 0  # the preset itself is untouched
    assert main(["finetune", "--preset", "mt10-2m"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: unknown preset 'mt10-2m'")
    assert "mt10-500k, mt10-1m, low-data" in err[0]


def test_learning_curve_has_training_success_and_evaluation_points(weak_bc, tmp_path):
    r = finetune(
        _ppo(weak_bc, tmp_path / "c", eval={"every": 400, "episodes": 1, "final_episodes": 1})
    )
    curve = json.loads((tmp_path / "c/learning_curve.json").read_text())
    assert len(curve["eval"]) >= 3 and curve["eval"][0]["env_steps"] == 0
    assert len(curve["train"]) >= 2  # per iteration, from the training episodes
    assert (tmp_path / "c/learning_curve.png").stat().st_size > 1000
    assert r["report"]["summary"]["mean"]["episodes"] == 1
    # where the wall-clock went: every phase of the run, adding up to the whole
    timing = json.loads((tmp_path / "c/timing.json").read_text())
    assert timing == r["timing"]
    phases = ("probe", "rollout", "update", "eval", "checkpoint")
    assert all(timing[p] > 0 for p in phases)
    assert sum(timing[p] for p in (*phases, "other")) == pytest.approx(timing["total"])
    tags = _tb_tags(tmp_path / "c/tb")
    assert {"time/rollout_share", "time/update_s", "time/eval_s"} <= tags
    # TensorBoard's evaluation curve is the learning curve's, its step-0 point included
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "c/tb"))
    acc.Reload()
    logged = [[e.step, e.value] for e in acc.Scalars("eval/success")]
    assert logged == [[p["env_steps"], p["success"]] for p in curve["eval"]]


def _tb_tags(tb_dir) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir))
    acc.Reload()
    return set(acc.Tags()["scalars"])


def test_a_killed_env_worker_ends_the_run_with_one_line_and_it_resumes(
    weak_bc, tmp_path, monkeypatch, capsys
):
    import os
    import signal

    from chunkrl.algos.rollout import ChunkRolloutCollector
    from chunkrl.cli import main

    calls = {"n": 0}
    real = ChunkRolloutCollector.collect

    def collect(self, *args, **kw):
        calls["n"] += 1
        if calls["n"] == 4:  # after the checkpoint of iteration 2
            os.kill(self.venv.worker_pid(1), signal.SIGKILL)
        return real(self, *args, **kw)

    monkeypatch.setattr(ChunkRolloutCollector, "collect", collect)
    args = [
        "finetune",
        "--init",
        str(weak_bc),
        "--run.run-dir",
        str(tmp_path / "k"),
        "--run.checkpoint-every",
        "2",
        "--env.tasks",
        "reach-v3",
        "--env.envs-per-task",
        "2",
        "--env.task-sampling",
        "uniform",
        "--ppo.steps",
        "1000",
        "--ppo.rollout-chunks",
        "8",
        "--eval.every",
        "0",
        "--eval.final-episodes",
        "0",
        "--run.no-progress",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "worker 1" in err[0] and "SIGKILL" in err[0], err
    assert "--run.resume" in err[0]
    monkeypatch.setattr(ChunkRolloutCollector, "collect", real)
    assert main([*args, "--run.resume"]) == 0
    assert (tmp_path / "k/policy.safetensors").exists()


def test_the_update_thread_count_changes_no_bits_at_small_minibatches(weak_bc, tmp_path):
    """Updates run on every core while the workers wait; at this minibatch (32) the weights
    are the same bits (at 256 they are not: BENCHMARKS.md, wall-clock)."""
    one = finetune(_ppo(weak_bc, tmp_path / "one", run={"num_threads": 1}))
    two = finetune(_ppo(weak_bc, tmp_path / "two", run={"num_threads": 2}))
    _same_weights(one["policy"], two["policy"])
    assert torch.get_num_threads() == 1  # back to one thread for the policy calls


def test_a_resumed_runs_probe_leaves_the_restored_generators_alone(weak_bc, tmp_path, monkeypatch):
    """The throughput probe of an ACT in train mode draws dropout masks from torch's global
    generator; after a resume it ran on the restored one and moved it (48 of 73 tensors of a
    resumed `--ppo.trainable all` run differed). A probe that draws stands in for it here."""
    import base64

    import numpy as np

    from chunkrl.algos import ppo

    real = ppo.throughput_probe

    def drawing(*args, **kwargs):
        torch.rand(8)
        return real(*args, **kwargs)

    monkeypatch.setattr(ppo, "throughput_probe", drawing)
    assert finetune(_ppo(weak_bc, tmp_path / "r"), halt_at=2)["halted_at"] == 2
    saved = load_tensors(tmp_path / "r/checkpoints/last_state.safetensors")[1]["global_rng"]
    seen = {}

    def first_iteration(*args, **kwargs):
        seen["torch"] = torch.get_rng_state()
        raise KeyboardInterrupt

    monkeypatch.setattr(ppo, "_train", first_iteration)
    with pytest.raises(KeyboardInterrupt):
        finetune(_ppo(weak_bc, tmp_path / "r", run={"num_workers": 0, "resume": True}))
    raw = np.frombuffer(base64.b64decode(saved["torch"]), dtype=np.uint8)
    assert torch.equal(seen["torch"], torch.from_numpy(raw.copy()))


def test_a_second_run_into_a_running_runs_folder_stops_before_touching_it(weak_bc, tmp_path):
    from chunkrl.algos.run_dir import _lock
    from chunkrl.core import ConfigError

    folder = tmp_path / "busy"
    assert finetune(_ppo(weak_bc, folder), halt_at=2)["halted_at"] == 2
    before = sorted(p.name for p in folder.rglob("*"))
    with _lock(folder):  # as the run that is still writing into it
        for run in ({"resume": True}, {"overwrite": True}):
            with pytest.raises(ConfigError, match="another chunkrl run is writing into"):
                finetune(_ppo(weak_bc, folder, run={"num_workers": 0, **run}))
    assert sorted(p.name for p in folder.rglob("*")) == before
    assert finetune(_ppo(weak_bc, folder, run={"num_workers": 0, "resume": True}))["env_steps"]
