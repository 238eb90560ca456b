import copy
import math

import numpy as np
import pytest
import torch

from chunkrl.algos import (
    BCConfig,
    DemoBuffer,
    PPOConfig,
    chunk_gae,
    decayed,
    finetune,
    linear,
    ppo_weight,
    td_targets,
    train_bc,
)
from chunkrl.algos.advantages import explained_variance
from chunkrl.algos.demo_starts import DemoStartCurriculum
from chunkrl.algos.goal_replay import FailedGoalReplay
from chunkrl.algos.ppo import normalize_per_task, ppo_losses, train_env_fns
from chunkrl.core import ConfigError
from chunkrl.data import Episode
from chunkrl.eval import evaluate
from chunkrl.policies import (
    GaussianChunkHead,
    MLPChunkPolicy,
    MLPPolicyConfig,
    load_policy,
    load_tensors,
)


def _t(x, dtype=torch.float32):
    return torch.tensor(x, dtype=dtype).view(-1, 1)


def test_chunk_gae_hand_computed_with_termination_mid_chunk():
    # 3 chunks; the last one was cut to 1 step by termination
    adv, ret = chunk_gae(
        _t([1.0, 2.0, 3.0]),
        _t([0.1, 0.2, 0.3]),
        _t([0.2, 0.3, 0.9]),
        _t([2, 2, 1], torch.long),
        _t([0, 0, 1], torch.bool),
        _t([0, 0, 0], torch.bool),
        gamma=0.5,
        lam=0.5,
    )
    d2 = 3 - 0.3  # no bootstrap at termination
    d1 = 2 + 0.25 * 0.3 - 0.2  # gamma^k with k = 2 steps
    d0 = 1 + 0.25 * 0.2 - 0.1
    a1 = d1 + 0.25 * 0.5 * d2  # decay (gamma^k * lambda)
    a0 = d0 + 0.25 * 0.5 * a1
    torch.testing.assert_close(adv.flatten(), torch.tensor([a0, a1, d2]))
    torch.testing.assert_close(ret.flatten(), torch.tensor([a0 + 0.1, a1 + 0.2, d2 + 0.3]))


def test_chunk_gae_truncation_bootstraps_and_cuts_recursion():
    g4 = 0.9**4
    adv, _ = chunk_gae(
        _t([1.0, 1.0, 1.0]),
        _t([0.0, 0.0, 0.0]),
        _t([0.5, 0.7, 0.2]),
        _t([4, 4, 4], torch.long),
        _t([0, 0, 0], torch.bool),
        _t([0, 1, 0], torch.bool),
        gamma=0.9,
        lam=1.0,
    )
    d = [1 + g4 * 0.5, 1 + g4 * 0.7, 1 + g4 * 0.2]  # truncation still bootstraps V
    torch.testing.assert_close(adv.flatten(), torch.tensor([d[0] + g4 * d[1], d[1], d[2]]))


def test_action_level_is_standard_gae():
    rng = np.random.default_rng(0)
    T = 6
    r, v, nv = (torch.tensor(rng.normal(size=(T, 2)), dtype=torch.float32) for _ in range(3))
    term = torch.zeros(T, 2, dtype=torch.bool)
    term[2, 0] = True
    trunc = torch.zeros(T, 2, dtype=torch.bool)
    adv, _ = chunk_gae(r, v, nv, torch.ones(T, 2, dtype=torch.long), term, trunc, 0.99, 0.95)
    ref = torch.zeros(T, 2)
    last = torch.zeros(2)
    for t in reversed(range(T)):
        nonterm = 1.0 - term[t].float()
        delta = r[t] + 0.99 * nv[t] * nonterm - v[t]
        last = delta + 0.99 * 0.95 * nonterm * last
        ref[t] = last
    torch.testing.assert_close(adv, ref)


def test_explained_variance():
    ret = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(ret, ret) == 1.0
    assert explained_variance(torch.full((4,), 2.5), ret) == 0.0  # the mean only
    # errors [0.5, -0.5, 0.5, -0.5]: var 1/3 against var(ret) 5/3
    assert explained_variance(ret + torch.tensor([0.5, -0.5, 0.5, -0.5]), ret) == pytest.approx(0.8)
    assert math.isnan(explained_variance(ret, torch.ones(4)))


def test_td_target():
    out = td_targets(
        _t([1.0, 2.0]), _t([10.0, 10.0]), _t([2, 1], torch.long), _t([0, 1], torch.bool), gamma=0.5
    )
    torch.testing.assert_close(out.flatten(), torch.tensor([1 + 0.25 * 10, 2.0]))


def test_beta_schedule_and_kl_decay():
    assert ppo_weight(0, 40_000) == 0.0
    assert ppo_weight(40_000, 40_000) == pytest.approx(math.tanh(1.0))
    assert ppo_weight(400_000, 40_000) == pytest.approx(1.0, abs=1e-8)
    assert ppo_weight(10, 0) == 1.0
    assert decayed(0.05, 0.9, 0) == 0.05 and decayed(0.05, 0.9, 2) == pytest.approx(0.05 * 0.81)
    assert linear(-1.0, -2.0, 0, 100) == -1.0 and linear(-1.0, -2.0, 25, 100) == -1.25
    assert linear(-1.0, -2.0, 500, 100) == -2.0


def _policy(h=4):
    torch.manual_seed(0)
    return MLPChunkPolicy(MLPPolicyConfig(obs_dim=6, action_dim=2, chunk_size=h, hidden=(32,)))


def test_first_minibatch_ratio_is_one_and_kl_anchor_zero_at_init():
    p = _policy()
    prior = copy.deepcopy(p).requires_grad_(False)
    obs = torch.randn(64, 6)
    with torch.no_grad():
        dist = p.distribution(obs, 3)
        chunks = dist.sample()
        logp = GaussianChunkHead.log_prob(dist, chunks)
        values = p.value(obs)
    out = ppo_losses(p, obs, chunks, logp, values, torch.randn(64), torch.randn(64), 0.2, 0.2)
    torch.testing.assert_close(out["ratio"], torch.ones(64))
    assert out["clipfrac"] == 0.0 and out["approx_kl"] == pytest.approx(0.0, abs=1e-7)
    kl = GaussianChunkHead.kl(p.distribution(obs, 3), prior.distribution(obs, 3))
    torch.testing.assert_close(kl, torch.zeros(64))
    with torch.no_grad():
        p.gaussian.log_std.add_(0.5)
    assert (GaussianChunkHead.kl(p.distribution(obs, 3), prior.distribution(obs, 3)) > 0).all()


def test_per_task_advantage_normalisation():
    # task 0's advantages are 100x task 1's: per task, both end up with mean 0 and std 1
    adv = torch.tensor([100.0, 300.0, 1.0, 3.0, 2.0, 200.0, 7.0])
    task = torch.tensor([0, 0, 1, 1, 1, 0, 2])
    out = normalize_per_task(adv, task)
    for t in (0, 1):
        sel = task == t
        assert out[sel].mean().item() == pytest.approx(0.0, abs=1e-6)
        assert out[sel].std().item() == pytest.approx(1.0, abs=1e-6)
    torch.testing.assert_close(out[task == 0], out[task == 1])  # same pattern, 100x scale
    assert out[6].item() == 0.0  # a lone sample is only centred
    # ppo_losses leaves already-normalised advantages alone when told to
    p = _policy(h=2)
    obs, chunks = torch.randn(4, 6), torch.randn(4, 2, 2)
    with torch.no_grad():
        logp = GaussianChunkHead.log_prob(p.distribution(obs, 2), chunks)
        values = p.value(obs)
    a = torch.tensor([1.0, 2.0, 3.0, 4.0])
    raw = ppo_losses(p, obs, chunks, logp, values, a, a, 0.2, None, normalize_adv=False)
    norm = ppo_losses(p, obs, chunks, logp, values, a, a, 0.2, None)
    assert raw["policy"].item() == pytest.approx(-2.5)  # ratio 1: -mean(adv)
    assert norm["policy"].item() == pytest.approx(0.0, abs=1e-6)


def test_chunk_log_prob_uses_only_executed_horizon():
    p = _policy(h=4)
    obs = torch.randn(5, 6)
    full = p.distribution(obs)
    first = p.distribution(obs, 1)
    x = full.sample()
    torch.testing.assert_close(
        GaussianChunkHead.log_prob(first, x[:, :1]), full.log_prob(x)[:, 0].sum(-1)
    )


def _ep(task_index, T):
    return Episode(
        obs=np.zeros((T, 6), np.float32),
        actions=np.zeros((T, 2), np.float32),
        rewards=np.zeros(T, np.float32),
        dones=np.zeros(T, bool),
        task="t",
        task_index=task_index,
        seed=0,
        success=True,
    )


def test_demo_buffer_admission_and_eviction():
    buf = DemoBuffer(6, 4, 2, capacity=60)
    buf.add_expert([_ep(0, 20), _ep(0, 30), _ep(1, 10)])
    assert buf.limits == {0: 30, 1: 10} and len(buf) == 60 - 0
    c = lambda n: (np.zeros((n, 6)), np.zeros((n, 4, 2)), np.ones((n, 4), bool))  # noqa: E731
    assert not buf.add_episode(0, False, 12, *c(3))  # failure
    assert not buf.add_episode(1, True, 11, *c(3))  # success but longer than limit 10
    assert buf.add_episode(0, True, 30, *c(8))  # at the limit: admitted
    # over capacity: oldest agent episode evicted, expert demos kept
    assert len(buf) == 60 and buf.agent_fraction == 0
    buf.capacity = 70
    assert buf.add_episode(1, True, 10, *c(3)) and buf.add_episode(0, True, 5, *c(2))
    assert len(buf) == 65
    assert buf.add_episode(0, True, 5, *c(6))  # 71 > 70: drops the first agent episode (3)
    assert len(buf) == 68 and (buf.admitted, buf.rejected, buf.rejected_too_long) == (4, 2, 1)
    obs, chunks, mask = buf.sample(16, torch.Generator().manual_seed(0))
    assert obs.shape == (16, 6) and chunks.shape == (16, 4, 2) and mask.shape == (16, 4)
    state = buf.state_tensors()
    other = DemoBuffer(6, 4, 2, capacity=70)
    other.add_expert([_ep(0, 20), _ep(0, 30), _ep(1, 10)])
    other.load_state_tensors(state)
    assert len(other) == len(buf) and (other.admitted, other.rejected_too_long) == (4, 1)
    state["counters"] = state["counters"][:3]  # a checkpoint from before that counter
    other.load_state_tensors(state)
    assert other.admitted == 4 and other.rejected_too_long == 0


def test_demo_buffer_task_balanced_sampling():
    def ep(task_index, T):  # every observation carries its task index, to read back
        e = _ep(task_index, T)
        e.obs[:] = task_index
        return e

    buf = DemoBuffer(6, 4, 2, capacity=1_000)
    buf.add_expert([ep(0, 90), ep(1, 10)])  # task 0 has 9x the windows
    gen = torch.Generator().manual_seed(0)
    share_of_task_1 = lambda **kw: buf.sample(4_000, gen, **kw)[0][:, 0].mean().item()  # noqa: E731
    assert share_of_task_1() == pytest.approx(0.1, abs=0.02)
    assert share_of_task_1(balance_tasks=True) == pytest.approx(0.5, abs=0.03)
    # the per-task index is rebuilt when the buffer changes: a third task gets its third
    c = (np.full((10, 6), 2.0), np.zeros((10, 4, 2)), np.ones((10, 4), bool))
    buf.limits[2] = 10
    assert buf.add_episode(2, True, 10, *c)
    tasks = buf.sample(6_000, gen, balance_tasks=True)[0][:, 0]
    for t in (0, 1, 2):
        assert (tasks == t).float().mean().item() == pytest.approx(1 / 3, abs=0.03)


def _bc(demos, run_dir, **kw):
    """A small, briefly trained BC policy (a weak start for RL); returns its path."""
    base = dict(steps=150, hidden=(64, 64), batch_size=64, eval_episodes=0, progress=False)
    return train_bc(BCConfig(dataset=demos, run_dir=run_dir, **{**base, **kw}))["policy"]


@pytest.fixture(scope="module")
def weak_bc(mt10_demos, tmp_path_factory):
    """A deliberately under-trained BC policy (weak start for RL)."""
    return _bc(mt10_demos, tmp_path_factory.mktemp("bc") / "bc")


def _ppo(init, run_dir, **kw):
    base = dict(
        init=init,
        run_dir=run_dir,
        tasks=("reach-v3",),
        envs_per_task=2,
        num_workers=0,
        rollout_chunks=8,
        minibatch_size=32,
        bc_batch_size=64,
        steps=1_000,
        eval_every=0,
        final_eval_episodes=0,
        checkpoint_every=2,
        warmup_steps=500,
        progress=False,
        max_episode_steps=100,
    )
    base.update(kw)
    return PPOConfig(**base)


def test_ppo_resume_continues_identically(weak_bc, tmp_path):
    # with every stateful option on: extra BC steps, quantile admission, short train episodes
    kw = dict(
        bc_extra_steps=2,
        admit_quantile=0.9,
        train_episode_steps=60,
        buffer_windows="steps",
        final_log_std=-1.5,
        value_task_heads=True,
        anneal_lr=True,
        advantage_norm="task",
        bc_task_balance=True,
    )
    a = finetune(_ppo(weak_bc, tmp_path / "a", **kw))
    h = finetune(_ppo(weak_bc, tmp_path / "b", halt_at=2, **kw))
    assert h["halted_at"] == 2
    b = finetune(_ppo(weak_bc, tmp_path / "b", resume=True, **kw))
    assert a["env_steps"] == b["env_steps"]
    # the buffer options were exercised: episodes were judged and at least one admitted
    admitted, rejected, *_ = load_tensors(tmp_path / "a/checkpoints/last_state.safetensors")[0][
        "extra.buffer.counters"
    ].tolist()
    assert admitted >= 1 and admitted + rejected >= 5
    ta, _ = load_tensors(a["policy"])
    tb, _ = load_tensors(b["policy"])
    assert ta["value_head.heads.weight"].shape[0] == 10  # rebuilt with one head per task
    for key in ta:
        torch.testing.assert_close(ta[key], tb[key], rtol=0, atol=0)


def test_ppo_with_self_bc_improves_weak_policy(weak_bc, tmp_path):
    """reach-v3 (the task BC finds hardest) from a 150-update BC policy: deterministic
    success on 20 held-out goals must rise within 40 k env steps (measured: 0.15 -> 0.40)."""
    tasks = ["reach-v3"]

    def success(path):
        res = evaluate(
            load_policy(path),
            "metaworld/mt10",
            20,
            tasks=tasks,
            num_workers=0,
            max_episode_steps=150,
            progress=False,
        )
        return np.mean([x.success for x in res])

    r = finetune(
        _ppo(
            weak_bc,
            tmp_path / "p",
            steps=40_000,
            envs_per_task=8,
            rollout_chunks=32,
            minibatch_size=64,
            num_workers=2,
            max_episode_steps=150,
            actor_lr=3e-4,
            bc_coef=0.1,
            checkpoint_every=100,
        )
    )
    s0, s1 = success(weak_bc), success(r["policy"])
    assert s1 >= s0 + 0.15, (s0, s1)


def test_log_std_follows_its_schedule_instead_of_the_losses(weak_bc, tmp_path):
    r = finetune(_ppo(weak_bc, tmp_path / "s", init_log_std=-1.0, final_log_std=-2.0))
    log_std = load_tensors(r["policy"])[0]["gaussian.log_std"]
    # set from the schedule before the last rollout (> 0 steps done, < all of them), and not
    # moved by the PPO or BC gradients (which would make the dimensions differ)
    assert torch.all(log_std == log_std.flatten()[0])
    assert -2.0 < log_std.flatten()[0].item() < -1.0


def test_annealed_learning_rates_fall_linearly_to_zero(weak_bc, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    r = finetune(_ppo(weak_bc, tmp_path / "lr", anneal_lr=True, actor_lr=2e-4))
    acc = EventAccumulator(str(tmp_path / "lr/tb"), size_guidance={"scalars": 0})
    acc.Reload()
    points = [(e.step, e.value) for e in acc.Scalars("schedule/actor_lr")]
    assert len(points) >= 3
    # set before each iteration's rollout from the env steps done so far
    for step, lr in points:
        expected = 2e-4 * max(0.0, 1 - step_before(points, step) / 1_000)  # _ppo: 1 000 steps
        assert lr == pytest.approx(expected, rel=1e-5)
    assert points[-1][1] < points[0][1] <= 2e-4 and r["env_steps"] >= 1_000


def step_before(points, step):
    """Env steps at the start of the iteration logged at `step` (the previous point's)."""
    steps = [s for s, _ in points]
    i = steps.index(step)
    return steps[i - 1] if i else 0


def test_ppo_bad_inputs_write_nothing(weak_bc, tmp_path):
    from chunkrl.core import ConfigError

    with pytest.raises(ConfigError, match="actor_lr must be > 0"):
        finetune(_ppo(weak_bc, tmp_path / "x", actor_lr=0.0))
    with pytest.raises(ConfigError, match="chunk 5 exceeds the policy's chunk size 4"):
        finetune(_ppo(weak_bc, tmp_path / "x", chunk=5))
    with pytest.raises(ConfigError, match="not in metaworld/mt10"):
        finetune(_ppo(weak_bc, tmp_path / "x", tasks=("reach-v2",)))
    with pytest.raises(ConfigError, match="admit_quantile must be in"):
        finetune(_ppo(weak_bc, tmp_path / "x", admit_quantile=1.5))
    with pytest.raises(ConfigError, match="train_episode_steps must be >= 1"):
        finetune(_ppo(weak_bc, tmp_path / "x", train_episode_steps=0))
    with pytest.raises(ConfigError, match="step_penalty must be >= 0"):
        finetune(_ppo(weak_bc, tmp_path / "x", step_penalty=-0.1))
    assert not (tmp_path / "x").exists()


def test_demo_buffer_quantile_admission_tightens_with_faster_successes():
    buf = DemoBuffer(6, 4, 2, capacity=1000, admit_quantile=0.5)
    buf.add_expert([_ep(0, 20), _ep(0, 30), _ep(0, 40)])
    c = lambda n: (np.zeros((n, 6)), np.zeros((n, 4, 2)), np.ones((n, 4), bool))  # noqa: E731
    assert buf.length_quantile(0, 0.5) == 30
    assert not buf.add_episode(0, True, 35, *c(9))  # under the limit 40, over the median 30
    assert buf.add_episode(0, True, 12, *c(3)) and buf.add_episode(0, True, 14, *c(4))
    assert buf.length_quantile(0, 0.5) == 20  # lengths 12 14 20 30 40
    assert not buf.add_episode(0, True, 25, *c(7))
    # eviction keeps the length statistics in step, and they survive a checkpoint
    buf.capacity = 98
    assert buf.add_episode(0, True, 16, *c(4))  # 90 + 3 + 4 + 4 > 98: drops the 12
    assert buf.length_quantile(0, 0.0) == 14
    other = DemoBuffer(6, 4, 2, capacity=98, admit_quantile=0.5)
    other.add_expert([_ep(0, 20), _ep(0, 30), _ep(0, 40)])
    other.load_state_tensors(buf.state_tensors())
    assert other.length_quantile(0, 0.0) == 14 and other.length_quantile(0, 0.5) == 20


def test_training_envs_get_the_configured_reward_and_episode_limit():
    # regression: reward_scale / success_bonus were once dropped on the way to the env
    cfg = PPOConfig(
        reward_mode="dense",
        reward_scale=0.01,
        success_bonus=10.0,
        step_penalty=0.02,
        max_episode_steps=500,
        train_episode_steps=200,
        envs_per_task=1,
    )
    env = train_env_fns(cfg, "metaworld/mt10", ["reach-v3"])[0]()
    try:
        assert env.unwrapped.max_episode_steps == 200
        u = env.unwrapped
        assert (u.reward_scale, u.success_bonus, u.step_penalty) == (0.01, 10.0, 0.02)
        env.reset(seed=0)
        _, r, *_ = env.step(np.zeros(4, np.float32))
        assert -0.02 < r < 0.08  # MetaWorld's dense reward (0-10) scaled by 0.01, minus 0.02
    finally:
        env.close()
    progress = PPOConfig(reward_mode="progress", gamma=0.97, envs_per_task=1)
    env = train_env_fns(progress, "metaworld/mt10", ["reach-v3"])[0]()
    assert (env.unwrapped.reward_mode, env.unwrapped.shaping_gamma) == ("progress", 0.97)
    env.close()
    going_on = PPOConfig(train_terminate_on_success=False, envs_per_task=1)
    env = train_env_fns(going_on, "metaworld/mt10", ["reach-v3"])[0]()
    assert not env.unwrapped.terminate_on_success
    env.close()
    from chunkrl.core import ConfigError

    with pytest.raises(ConfigError, match="needs buffer_windows='steps'"):
        PPOConfig(train_terminate_on_success=False, buffer_windows="chunks").validate()


def test_ppo_episodes_that_go_on_after_success(weak_bc, tmp_path):
    r = finetune(
        _ppo(
            weak_bc,
            tmp_path / "p",
            train_terminate_on_success=False,
            buffer_windows="steps",
            checkpoint_every=10,  # episode boundaries every 320 steps per env
        )
    )
    assert r["env_steps"] >= 1_000
    # 2 envs x 512 steps, 100-step episodes that run to the limit: about 10 were judged
    admitted, rejected, *_ = load_tensors(tmp_path / "p/checkpoints/last_state.safetensors")[0][
        "extra.buffer.counters"
    ].tolist()
    assert admitted + rejected >= 6


def test_task_allocator_gives_failing_tasks_more_envs_and_balances_workers():
    from chunkrl.algos.task_sampling import TaskAllocator

    # pool: 4 copies of tasks 3 and 7 (suite indices), copy-major; worker 0 holds copies 0-1
    tasks = np.array([3, 7] * 4)
    workers = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    alloc = TaskAllocator(tasks, workers, num_active=4, floor=0.05)
    assert alloc.counts().tolist() == [2, 2]  # no data yet: uniform
    for _ in range(10):
        alloc.record(3, True)  # task 3 solved, task 7 failing
        alloc.record(7, False)
    alloc.update()
    assert alloc.counts().tolist() == [1, 3]
    ids = alloc.active_ids()
    assert tasks[ids].tolist() == [3, 7, 7, 7]
    assert sorted(workers[ids[1:]].tolist()) == [0, 0, 1]  # task 7's envs alternate workers
    # the moving average: one more all-success window for task 7 moves it half way
    alloc.record(7, True)
    alloc.update()
    assert alloc.success.tolist() == [1.0, 0.5]
    restored = TaskAllocator(tasks, workers, num_active=4)
    restored.load_state(alloc.state())
    assert restored.counts().tolist() == alloc.counts().tolist()
    # capped by the pool: at most 4 envs for a task even if it takes all the weight
    big = TaskAllocator(tasks, workers, num_active=8)
    assert big.counts().tolist() == [4, 4]


def test_adaptive_task_sampling_runs_and_resumes_identically(weak_bc, tmp_path):
    kw = dict(
        tasks=("reach-v3", "drawer-close-v3"),
        task_sampling="adaptive",
        envs_per_task=2,
        max_envs_per_task=3,
        num_workers=2,
        rollout_chunks=4,
        train_episode_steps=16,  # episodes end (and are counted) between boundaries
        steps=1_500,
        goal_replay=0.5,  # replays go through the pool's auto-resets
        demo_starts=0.3,  # and so do starts from demo states
        demo_start_stride=3,
    )
    a = finetune(_ppo(weak_bc, tmp_path / "a", **kw))
    finetune(_ppo(weak_bc, tmp_path / "b", halt_at=2, **kw))
    b = finetune(_ppo(weak_bc, tmp_path / "b", resume=True, **kw))
    assert a["env_steps"] == b["env_steps"]
    meta = load_tensors(tmp_path / "a/checkpoints/last_state.safetensors")[1]
    assert all(x is not None for x in meta["task_sampler"]["success"])  # both tasks measured
    replayed, _, _ = meta["goal_replay"]["counters"]
    assert replayed >= 1  # failed goals were stored and replayed (16-step episodes fail)
    assert meta["demo_starts"]["starts"] >= 1
    ta, _ = load_tensors(a["policy"])
    tb, _ = load_tensors(b["policy"])
    for key in ta:
        torch.testing.assert_close(ta[key], tb[key], rtol=0, atol=0)


def test_demo_start_curriculum_moves_back_after_successes_and_stops_at_the_start():
    demos = {0: [(11, np.arange(12.0)[:, None]), (12, np.arange(8.0)[:, None])], 1: []}
    cur = DemoStartCurriculum(1.0, demos, stride=5, window=2, threshold=0.5)
    rng = np.random.default_rng(0)
    assert cur.next_start(1, rng) is None  # a task without demos starts at a reset
    for _ in range(4):
        seed, prefix = cur.next_start(0, rng)
        length = {11: 12, 12: 8}[seed]
        assert len(prefix) == length - 5  # 5 steps before the demo's end
        np.testing.assert_array_equal(prefix[:, 0], np.arange(length - 5))  # its first actions
    cur.record(0, True)
    cur.record(0, False)  # 1 of 2 >= 0.5: five steps further back
    assert cur.back[0] == 10 and cur.outcomes[0] == []
    cur.record(0, False)
    cur.record(0, False)  # 0 of 2: stays
    assert cur.back[0] == 10
    _, prefix = cur.next_start(0, rng)
    assert len(prefix) in (0, 2)  # the 8-step demo from its reset, the 12-step one at step 2
    saved = cur.state()
    cur.record(0, True)
    cur.record(0, True)  # back 15 >= the longest demo: the task's curriculum is done
    assert not cur.active(0) and cur.next_start(0, rng) is None
    again = DemoStartCurriculum(1.0, demos, stride=5, window=2)
    again.load_state(saved)
    assert again.back == {0: 10} and again.starts == 5
    with pytest.raises(ConfigError, match="demo_starts"):
        DemoStartCurriculum(0.0, demos)


def test_failed_goal_replay_keeps_failures_until_solved_or_given_up():
    replay = FailedGoalReplay(prob=1.0, max_tries=2, capacity=2)
    rng = np.random.default_rng(0)
    goal, replayed = replay.next_goal(0, rng, 1000)
    assert not replayed and 0 <= goal < 1000  # nothing stored yet: a fresh goal
    replay.record(0, 5, success=True, replayed=False)  # successes are not stored
    replay.record(0, 6, success=False, replayed=False)
    replay.record(1, 7, success=False, replayed=False)
    assert replay.next_goal(0, rng, 1000) == (6, True)  # per task
    assert replay.next_goal(1, rng, 1000) == (7, True)
    replay.record(0, 6, success=False, replayed=True)  # one failed retry: kept
    assert len(replay) == 2
    replay.record(0, 6, success=False, replayed=True)  # max_tries reached: given up
    replay.record(1, 7, success=True, replayed=True)  # solved: removed
    assert len(replay) == 0 and (replay.replayed, replay.solved, replay.dropped) == (3, 1, 1)
    for g in (1, 2, 3):  # capacity 2 per task: the oldest goes
        replay.record(0, g, success=False, replayed=False)
    assert list(replay.goals[0]) == [2, 3]
    # prob 0 never replays: the same goals as with an empty store
    never, empty = FailedGoalReplay(0.0), FailedGoalReplay(0.0)
    never.load_state(replay.state())
    assert never.goals == replay.goals
    a, b = np.random.default_rng(1), np.random.default_rng(1)
    assert [never.next_goal(0, a, 10**6) for _ in range(5)] == [
        empty.next_goal(0, b, 10**6) for _ in range(5)
    ]
    with pytest.raises(ConfigError, match="goal_replay"):
        FailedGoalReplay(1.5)
    # solves=2: a goal stays until it has been solved twice
    twice = FailedGoalReplay(prob=1.0, solves=2)
    twice.record(0, 9, success=False, replayed=False)
    twice.record(0, 9, success=True, replayed=True)
    assert 9 in twice.goals[0]
    twice.record(0, 9, success=True, replayed=True)
    assert 9 not in twice.goals[0] and twice.solved == 1


def test_ppo_with_task_heads_trains_only_the_heads_of_its_tasks(mt10_demos, tmp_path):
    """A task-heads policy fine-tuned on reach alone: reach's actor and value heads move,
    push's stay exactly as they were (Adam steps of a zero gradient are zero)."""
    bc = _bc(mt10_demos, tmp_path / "bc", steps=50, hidden=(32, 32), task_heads=True)
    r = finetune(_ppo(bc, tmp_path / "p"))
    before, _ = load_tensors(bc)
    after, _ = load_tensors(r["policy"])
    reach, push = 0, 1  # MT10 order
    for key in ("heads.weight", "value_head.heads.weight"):
        assert not torch.equal(after[key][reach], before[key][reach]), key
        torch.testing.assert_close(after[key][push], before[key][push], rtol=0, atol=0)
    assert not torch.equal(after["net.0.weight"], before["net.0.weight"])  # shared trunk


def test_ppo_adds_task_heads_to_a_shared_output_bc_policy(weak_bc, tmp_path):
    """--task-heads on a plain BC checkpoint: every task's head starts as the shared output
    layer; fine-tuning on reach moves reach's head only."""
    r = finetune(_ppo(weak_bc, tmp_path / "p", task_heads=True, value_task_heads=True))
    before, _ = load_tensors(weak_bc)
    after, _ = load_tensors(r["policy"])
    shared = before["net.4.weight"].T  # hidden=(64, 64): net.0, net.2, output net.4
    reach, push = 0, 1
    torch.testing.assert_close(after["heads.weight"][push], shared, rtol=0, atol=0)
    assert not torch.equal(after["heads.weight"][reach], shared)
    assert load_policy(r["policy"]).config.task_heads
