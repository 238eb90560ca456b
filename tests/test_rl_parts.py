"""Unit tests of the RL parts on their own: advantages, losses, the demo buffer, episode
starts, the env scheduler and the rollout collector (against a scripted counting env)."""

import math
import os
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from chunkrl.algos import DemoBuffer, chunk_gae, linear, ppo_weight
from chunkrl.algos.advantages import explained_variance
from chunkrl.algos.demo_starts import DemoStartCurriculum
from chunkrl.algos.env_scheduler import AdaptiveTasks, AllEnvs
from chunkrl.algos.goal_replay import FailedGoalReplay
from chunkrl.algos.ppo_update import KLAnchor, ppo_losses, ppo_update
from chunkrl.algos.rollout import ChunkRolloutCollector
from chunkrl.algos.starts import Chain, FreshGoals, Start
from chunkrl.core import EVAL_SEED_BASE, ConfigError
from chunkrl.data import Episode
from chunkrl.envs import ChunkVecEnv
from chunkrl.policies import ActorCritic, GaussianChunkHead, MLPChunkPolicy, MLPPolicyConfig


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


def test_beta_schedule_and_linear_decay():
    assert ppo_weight(0, 40_000) == 0.0
    assert ppo_weight(40_000, 40_000) == pytest.approx(np.tanh(1.0))
    assert ppo_weight(400_000, 40_000) == pytest.approx(1.0, abs=1e-8)
    assert ppo_weight(10, 0) == 1.0
    assert linear(-1.0, -2.0, 0, 100) == -1.0 and linear(-1.0, -2.0, 25, 100) == -1.25
    assert linear(-1.0, -2.0, 500, 100) == -2.0


def _ac(h=4, obs_dim=6, **kw):
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(obs_dim=obs_dim, action_dim=2, chunk_size=h, hidden=(32,))
    return ActorCritic(MLPChunkPolicy(cfg), **kw)


def _scored(p, n: int, h: int = 2):
    """`n` random observations and chunks, with the policy's log-probs and values of them."""
    obs, chunks = torch.randn(n, 6), torch.randn(n, h, 2)
    with torch.no_grad():
        logp = GaussianChunkHead.log_prob(p.distribution(obs, h), chunks)
        values = p.value(obs)
    return obs, chunks, logp, values


def test_first_minibatch_ratio_is_one_and_kl_anchor_zero_at_init():
    p = _ac()
    import copy

    anchor = KLAnchor(copy.deepcopy(p).requires_grad_(False), coef=0.5, decay=0.9)
    obs = torch.randn(64, 6)
    with torch.no_grad():
        dist = p.distribution(obs, 3)
        chunks = dist.sample()
        logp = GaussianChunkHead.log_prob(dist, chunks)
        values = p.value(obs)
    out = ppo_losses(p, obs, chunks, logp, values, torch.randn(64), torch.randn(64), 0.2, 0.2)
    assert out["clipfrac"] == 0.0 and out["approx_kl"] == pytest.approx(0.0, abs=1e-7)
    loss, kl = anchor.loss(p, obs, p.distribution(obs, 3))
    assert kl == pytest.approx(0.0, abs=1e-7)
    with torch.no_grad():
        p.gaussian.log_std.add_(0.5)
    loss, kl = anchor.loss(p, obs, p.distribution(obs, 3))
    assert kl > 0 and loss.item() == pytest.approx(0.5 * kl)
    anchor.set_iteration(2)  # beta_KL decays per iteration; 0 turns the term off
    assert anchor.beta == pytest.approx(0.5 * 0.81)
    assert KLAnchor(None, 0.0, 1.0).loss(p, obs, None) is None


def test_target_kl_ends_the_update_before_the_step_of_a_minibatch_past_it():
    p = _ac(h=2)
    obs, chunks, logp, values = _scored(p, 32)
    batch = {"obs": obs, "chunks": chunks, "logp": logp - 1.0, "values": values}
    batch |= {"adv": torch.randn(32), "ret": torch.randn(32)}  # logp 1 nat off: KL ~0.72
    opt = torch.optim.Adam(p.parameters(), lr=1e-2)
    before = [q.detach().clone() for q in p.parameters()]

    class Cfg:
        epochs, minibatch_size, clip, value_clip, ent_coef, vf_coef = 2, 8, 0.2, None, 0.0, 0.5
        max_grad_norm, target_kl = 0.5, 0.5

    stats = ppo_update(p, opt, batch, Cfg, 1.0, [], torch.Generator().manual_seed(0))
    assert stats["ppo/stopped_early"] == 1.0 and stats["ppo/approx_kl"] > 0.5
    assert all(torch.equal(a, b) for a, b in zip(before, p.parameters()))  # no step taken
    Cfg.target_kl = None
    stats = ppo_update(p, opt, batch, Cfg, 1.0, [], torch.Generator().manual_seed(0))
    assert "ppo/stopped_early" not in stats and math.isfinite(stats["loss/policy"])
    assert not all(torch.equal(a, b) for a, b in zip(before, p.parameters()))


def test_ppo_losses_normalise_advantages_per_minibatch():
    p = _ac(h=2)
    obs, chunks, logp, values = _scored(p, 4)
    a = torch.tensor([1.0, 2.0, 3.0, 4.0])
    out = ppo_losses(p, obs, chunks, logp, values, a, a, 0.2, None)
    assert out["policy"].item() == pytest.approx(0.0, abs=1e-6)  # ratio 1, mean-0 advantages


def test_an_overflowing_likelihood_ratio_gives_a_finite_loss_and_gradient():
    """A chunk whose log-ratio is far past exp's range (old log-prob 1000 nats lower) with a
    negative advantage: the loss and every gradient stay finite, and that sample passes none."""
    p = _ac(h=2)
    obs, chunks, logp, values = _scored(p, 4)
    logp[0] -= 1000.0
    adv = torch.tensor([-1.0, 0.5, 0.2, 0.3])
    out = ppo_losses(p, obs, chunks, logp, values, adv, adv, 0.2, None)
    assert torch.isfinite(out["policy"]) and math.isfinite(out["approx_kl"])
    out["policy"].backward()
    grads = [q.grad for q in p.parameters() if q.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_chunk_log_prob_uses_only_executed_horizon():
    p = _ac(h=4)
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
    # within the length limit, but its 8 windows cannot sit beside the 60 expert ones: refused,
    # not counted as admitted and evicted at once
    assert not buf.add_episode(0, True, 30, *c(8))
    assert len(buf) == 60 and buf.agent_fraction == 0 and buf.admitted == 0
    assert (buf.rejected, buf.rejected_too_long, buf.rejected_no_room) == (3, 1, 1)
    buf.capacity = 70
    assert buf.add_episode(0, True, 30, *c(8))  # at the limit: admitted
    # over capacity: oldest agent episode evicted, expert demos kept
    assert buf.add_episode(1, True, 10, *c(3)) and buf.add_episode(0, True, 5, *c(2))
    assert len(buf) == 65
    assert buf.add_episode(0, True, 5, *c(6))  # 71 > 70: drops the oldest agent episode (3)
    assert len(buf) == 68 and (buf.admitted, buf.rejected, buf.rejected_too_long) == (4, 3, 1)
    obs, chunks, mask = buf.sample(16, torch.Generator().manual_seed(0))
    assert obs.shape == (16, 6) and chunks.shape == (16, 4, 2) and mask.shape == (16, 4)
    state = buf.state_tensors()
    other = DemoBuffer(6, 4, 2, capacity=70)
    other.add_expert([_ep(0, 20), _ep(0, 30), _ep(1, 10)])
    other.load_state_tensors(state)
    assert len(other) == len(buf) and (other.admitted, other.rejected_too_long) == (4, 1)
    assert other.rejected_no_room == 1
    for got, want in zip(other.tensors(), buf.tensors()):  # every sample, in order
        assert torch.equal(got, want)
    assert len(state) == 7  # the agent episodes end to end: one tensor per field
    n = int(state["counters"][2])  # checkpoints written before: four tensors per episode
    ends = np.cumsum(state["agent.lengths"].numpy())[:-1]
    old = {k: v for k, v in state.items() if not k.startswith("agent.")}
    old["counters"] = old["counters"][:4]  # before the no-room count
    for field in ("obs", "chunks", "mask", "task"):
        for i, part in enumerate(np.split(state[f"agent.{field}"].numpy(), ends)):
            old[f"agent.{i}.{field}"] = torch.as_tensor(part)
    other.load_state_tensors(old)
    assert n == 2 and all(torch.equal(a, b) for a, b in zip(other.tensors(), buf.tensors()))
    assert other.rejected_no_room == 0
    fresh = DemoBuffer(6, 4, 2, capacity=70)  # no agent episodes yet
    fresh.add_expert([_ep(0, 20)])
    other.load_state_tensors(fresh.state_tensors())
    assert other.agent_fraction == 0 and other.admitted == 0


def test_demo_buffer_takes_a_trajectory_as_a_window_at_every_step():
    buf = DemoBuffer(6, 3, 2, capacity=100)
    buf.add_expert([_ep(0, 10)])
    obs = np.arange(5, dtype=np.float32)[:, None].repeat(6, 1)
    actions = np.arange(10, dtype=np.float32).reshape(5, 2)
    assert buf.add_trajectory(0, True, 5, obs, actions)
    o, c, m, _ = (x[10:] for x in buf.tensors())  # the agent's windows follow the expert's
    assert len(o) == 5 and o[:, 0].tolist() == [0, 1, 2, 3, 4]
    torch.testing.assert_close(c[3, :2], torch.as_tensor(actions[3:5]))  # window from step 3
    assert m.tolist()[3] == [True, True, False] and m.tolist()[4] == [True, False, False]
    assert not buf.add_trajectory(0, True, 11, np.zeros((11, 6)), np.zeros((11, 2)))  # too long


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
    # an outcome of a start drawn before the last move does not count at the new level: the
    # collector draws each env's next start an episode ahead
    stale = again.next(0, rng)
    assert stale.level == 10 and Start.from_json(stale.to_json()).level == 10
    again.record(0, True, level=10)
    again.record(0, True, level=10)  # 2 of 2 at back 10: back 15
    again.record(0, True, level=10)
    again.record(0, True, level=10)  # drawn at 10: would have moved it on to 20
    assert again.back[0] == 15 and again.outcomes[0] == []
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


class _Source:
    """Answers for the tasks in `mine` with seeds 100, 101, ...; records what it is told."""

    def __init__(self, mine, source="replay"):
        self.mine, self.source, self.seed, self.told = set(mine), source, 100, []

    def next(self, task, rng):
        if task not in self.mine:
            return None
        self.seed += 1
        return Start(self.seed, self.source)

    def on_episode_end(self, task, start, success):
        self.told.append((task, start.seed, success))

    def state(self):
        return {"seed": self.seed}

    def load_state(self, state):
        self.seed = state["seed"]


def test_chain_asks_its_sources_in_order_and_tells_them_all():
    first, second = _Source({0}), _Source({0, 1})
    chain = Chain([first, second, FreshGoals()])
    rng = np.random.default_rng(0)
    assert chain.next(0, rng).seed == 101 and first.seed == 101 and second.seed == 100
    assert chain.next(1, rng).seed == 101 and second.seed == 101
    fresh = chain.next(2, rng)
    assert fresh.source == "fresh" and 0 <= fresh.seed < EVAL_SEED_BASE
    chain.on_episode_end(2, fresh, False)
    assert first.told == second.told == [(2, fresh.seed, False)]
    restored = Chain([_Source({0}), _Source({0, 1}), FreshGoals()])
    restored.load_state(chain.state())
    assert restored.next(0, rng).seed == 102
    assert chain.find(FreshGoals) is chain.sources[2] and chain.find(FailedGoalReplay) is None


def test_demo_starts_and_goal_replay_keep_their_outcomes_apart():
    demos = {0: [(7, np.zeros((30, 2), np.float32))]}
    curriculum = DemoStartCurriculum(1.0, demos, stride=5, window=1)
    replay = FailedGoalReplay(1.0)
    chain = Chain([curriculum, replay, FreshGoals()])
    rng = np.random.default_rng(0)
    demo = chain.next(0, rng)
    assert demo.from_demo and demo.seed == 7 and demo.replay_actions.shape == (25, 2)
    assert demo.reset_spec().seed == 7 and demo.reset_spec().replay_actions.shape == (25, 2)
    chain.on_episode_end(0, demo, False)  # a failed demo start: not a goal to replay
    assert len(replay) == 0 and curriculum.back[0] == 5
    goal = chain.next(1, rng)  # task 1 has no demos: replay's answer (fresh, empty store)
    assert goal.source == "fresh"
    chain.on_episode_end(1, goal, False)
    again = chain.next(1, rng)
    assert list(replay.goals[1]) == [goal.seed] and (again.seed, again.source) == (
        goal.seed,
        "replay",
    )
    chain.on_episode_end(0, demo, True)  # the curriculum moves back after a success
    assert curriculum.back[0] == 10
    again = Start.from_json(demo.to_json())
    assert again.seed == demo.seed and again.source == "demo"
    np.testing.assert_array_equal(again.replay_actions, demo.replay_actions)


class _SeedEnv(gym.Env):
    """Obs = [goal seed, step]; an episode lasts `seed % 3 + 2` steps and succeeds on even
    seeds; step t pays t and reaches stage t; records every reset."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, task_index, log):
        self.task_index, self.task, self.log = task_index, f"t{task_index}", log

    def reset(self, *, seed=None, options=None):
        self.seed_, self.t = seed, 0
        self.log.append((self.task_index, seed, options))
        return np.array([seed, 0], np.float32), {}

    def step(self, action):
        self.t += 1
        done = self.t >= self.seed_ % 3 + 2
        success = done and self.seed_ % 2 == 0
        obs = np.array([self.seed_, self.t], np.float32)
        info = {"success": success, "stage": self.t}
        return obs, float(self.t), success, done and not success, info


def test_collector_hands_each_env_its_next_start_and_reports_every_outcome():
    log = []
    venv = ChunkVecEnv([lambda i=i: _SeedEnv(i, log) for i in range(2)], num_workers=0)
    source = _Source({0, 1})
    collector = ChunkRolloutCollector(venv, Chain([source]), np.random.default_rng(0), k=2)
    collector.begin(np.array([0, 1]))
    # each env's current start, then its next one (handed to the env ahead of its auto-reset)
    assert [(s.seed, n.seed) for s, n in zip(collector.now, collector.next)] == [
        (101, 103),
        (102, 104),
    ]
    ac = _ac(h=2, obs_dim=2)
    rollout, ends = collector.collect(ac, 6)
    assert rollout.obs.shape == (6, 2, 2) and rollout.chunks.shape == (6, 2, 2, 2)
    assert rollout.env_steps == int(rollout.steps.sum())
    for end in ends:  # lengths and outcomes follow from each episode's seed
        length = end.start.seed % 3 + 2
        assert end.length == length and end.success == (end.start.seed % 2 == 0)
        assert end.obs.shape == (length, 2) and (end.obs[:, 0] == end.start.seed).all()
        assert end.obs[:, 1].tolist() == list(range(length))
        assert np.abs(end.actions).max() <= 1.0
        assert end.episode_return == length * (length + 1) / 2 and end.max_stage == length
    assert source.told == [(e.task, e.start.seed, e.success) for e in ends]
    # every env was reset on its starts in the order they were handed out, nothing else
    for env in (0, 1):
        seeds = [s for t, s, _ in log if t == env]
        mine = [e.start.seed for e in ends if e.task == env]
        assert seeds[: len(mine)] == mine and seeds[len(mine)] == collector.now[env].seed
    # a restore restarts the current episodes from their starts
    log.clear()
    collector.restore(collector.parse_state(collector.state()))
    assert [(t, s) for t, s, _ in log] == [(0, collector.now[0].seed), (1, collector.now[1].seed)]
    venv.close()


class _UnevenSeedEnv(_SeedEnv):
    """A `_SeedEnv` whose steps take `delay` seconds: one worker's envs run slow, so the
    other runs ahead of it."""

    def __init__(self, task_index, delay):
        super().__init__(task_index, [])
        self.delay = delay

    def step(self, action):
        time.sleep(self.delay)
        return super().step(action)


def _collect_twice(overlapped: bool, decisions: int):
    """Two rollouts of 4 envs on 2 worker processes, worker 1's envs slow; episodes of 2-4
    steps at k = 2, so most decisions end one and many new episodes end in their first."""
    fns = [lambda i=i: _UnevenSeedEnv(i, 0.004 if i >= 2 else 0.0) for i in range(4)]
    venv = ChunkVecEnv(fns, num_workers=2)
    collector = ChunkRolloutCollector(venv, Chain([_Source(range(4))]), np.random.default_rng(0), 2)
    assert venv.overlappable
    collector._overlap_pays = lambda ac: overlapped
    collector.begin(np.arange(4))
    ac, out = _ac(h=2, obs_dim=2), []
    torch.manual_seed(1)
    for _ in range(2):
        rollout, ends = collector.collect(ac, decisions)
        summary = [
            (e.task, e.start.seed, e.success, e.length, e.episode_return, e.max_stage) for e in ends
        ]
        out.append((rollout, summary, ends))
    venv.close()
    return out


def test_workers_stepped_one_at_a_time_give_the_same_rollouts_as_stepped_together(
    monkeypatch,
):
    from chunkrl.algos import rollout as rollout_module

    held = []
    book = rollout_module._Overlapped._book

    def counting_book(self, t):
        held.extend(self.held.get(t, []))
        book(self, t)

    monkeypatch.setattr(rollout_module._Overlapped, "_book", counting_book)
    together, apart = _collect_twice(False, 10), _collect_twice(True, 10)
    assert held  # worker 0 ran ahead, and envs waited at an episode end for their next start
    for (r1, e1, ends1), (r2, e2, ends2) in zip(together, apart):
        assert e1 == e2 and len(e1) > 10  # the same starts handed out in the same order
        for key in ("obs", "chunks", "logp", "values", "rewards", "steps", "final_obs"):
            assert torch.equal(getattr(r1, key), getattr(r2, key)), key
        assert torch.equal(r1.terminated, r2.terminated)
        assert torch.equal(r1.truncated, r2.truncated)
        assert r1.env_steps == r2.env_steps
        for a, b in zip(ends1, ends2):
            np.testing.assert_array_equal(a.obs, b.obs)
            np.testing.assert_array_equal(a.actions, b.actions)


def test_workers_are_stepped_apart_only_where_the_extra_policy_calls_pay(monkeypatch):
    monkeypatch.setattr("chunkrl.algos.rollout.usable_cores", lambda: 2)  # whatever this host has
    venv = ChunkVecEnv([lambda i=i: _SeedEnv(i, []) for i in range(4)], num_workers=2)
    collector = ChunkRolloutCollector(venv, Chain([_Source(range(4))]), np.random.default_rng(0), 2)
    ac = _ac(h=2, obs_dim=2)
    assert not collector._overlap_pays(ac)  # nothing measured yet: the first rollout steps together
    collector.begin(np.arange(4))
    collector.collect(ac, 3)
    policy_s, sim_s = collector._last_costs
    assert policy_s > 0 and sim_s >= 0
    collector._last_costs = (0.001, 0.02)  # a cheap MLP beside MetaWorld chunks
    assert collector._overlap_pays(ac)
    collector._last_costs = (0.005, 0.02)  # the ACT at k = 8: the extra call takes a core too long
    assert not collector._overlap_pays(ac)
    collector._last_costs = (0.004, 0.001)  # the ACT at action level
    assert not collector._overlap_pays(ac)
    collector._last_costs = (0.001, 0.02)
    monkeypatch.setattr("chunkrl.algos.rollout.usable_cores", lambda: 1)
    assert not collector._overlap_pays(ac)  # more workers than cores: they share them anyway
    venv.close()
    in_process = ChunkVecEnv([lambda: _SeedEnv(0, [])] * 2, num_workers=0)
    collector = ChunkRolloutCollector(
        in_process, Chain([_Source({0})]), np.random.default_rng(0), 2
    )
    collector._last_costs = (0.0, 1.0)
    assert not collector._overlap_pays(ac)  # one process: nothing to overlap
    in_process.close()


def test_schedulers_say_which_envs_run_and_when_they_change():
    uniform = AllEnvs(4)
    assert uniform.active_envs().tolist() == [0, 1, 2, 3] and not uniform.boundary(10)
    tasks, workers = np.array([0, 1] * 3), np.array([0, 0, 0, 1, 1, 1])
    adaptive = AdaptiveTasks(tasks, workers, num_active=4, floor=0.05, every=3)
    assert [adaptive.boundary(i) for i in range(4)] == [True, False, False, True]
    for _ in range(5):
        adaptive.record(0, True)
        adaptive.record(1, False)
    active = adaptive.reschedule()
    assert tasks[active].tolist() == [0, 1, 1, 1] and adaptive.counts() == {0: 1, 1: 3}
    other = AdaptiveTasks(tasks, workers, num_active=4, floor=0.05, every=3)
    other.load_state(adaptive.state())
    assert other.active_envs().tolist() == active.tolist()


def test_the_trainers_adamw_takes_the_same_steps_as_torchs_default():
    """The trainers' multi-tensor AdamW must not move a stored result: its weights after 30
    steps (two learning rates, weight decay, clipped gradients) equal the default's bit for bit."""
    from chunkrl.algos.training_state import adamw

    def train(make_opt) -> torch.Tensor:
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(9, 32), torch.nn.Tanh(), torch.nn.Linear(32, 5))
        first, second = list(net.parameters())[:2], list(net.parameters())[2:]
        opt = make_opt([{"params": first, "lr": 1e-3}, {"params": second, "lr": 3e-4}])
        gen = torch.Generator().manual_seed(1)
        for _ in range(30):
            opt.zero_grad()
            (net(torch.randn(64, 9, generator=gen)) ** 2).mean().backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 0.5)
            opt.step()
        return torch.cat([p.detach().flatten() for p in net.parameters()])

    ours = train(lambda groups: adamw(groups, weight_decay=1e-4))
    default = train(lambda groups: torch.optim.AdamW(groups, weight_decay=1e-4))
    assert adamw([torch.zeros(1, requires_grad=True)]).defaults["foreach"] is True
    assert torch.equal(ours, default)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_the_update_runs_on_the_cores_this_process_may_use(tmp_path):
    """`run.num_threads` 0 means the usable cores (a cpuset, a pinned worker), not the
    machine's: two threads on one allowed core would only contend."""
    from chunkrl.algos.lifecycle import RunLifecycle, usable_cores
    from chunkrl.algos.run_dir import RunConfig

    class Cfg:
        run = RunConfig(run_dir=tmp_path / "r")

    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        assert usable_cores() == 1
        with RunLifecycle(Cfg(), total=1, desc="t").updating():
            assert torch.get_num_threads() == 1
    finally:
        os.sched_setaffinity(0, before)
    assert usable_cores() == len(before)


def test_a_clipped_step_on_a_non_finite_loss_or_gradient_leaves_the_weights():
    """The one optimiser step of BC, PPO and the self-BC extra steps (training_state)."""
    from chunkrl.algos.training_state import adamw, clipped_step

    net = torch.nn.Linear(3, 1)
    opt, before = adamw(net.parameters(), lr=0.1), [p.clone() for p in net.parameters()]
    x = torch.ones(2, 3)
    nan_loss = net(x).sum() * float("nan")
    inf_grad = torch.sqrt(net.weight - net.weight.detach()).sum() + net(x).sum()  # finite: 0 + ..
    assert torch.isfinite(inf_grad)
    assert clipped_step(net, opt, nan_loss, 1.0)[0] == "loss/total"
    assert clipped_step(net, opt, inf_grad, 1.0)[0] == "grad_norm"
    assert all(torch.equal(p, b) for p, b in zip(net.parameters(), before))
    assert clipped_step(net, opt, net(x).sum(), 1.0) is None
    assert not torch.equal(net.weight, before[0])


def test_iteration_scalars_log_the_highest_stage_only_on_a_staged_suite():
    """`train/max_stage` is the mean highest stage of the iteration's training episodes where
    the suite's reward has stages (ALOHA), and absent elsewhere (no constant-0 curve)."""
    from types import SimpleNamespace

    from chunkrl.algos.rollout import EpisodeEnd
    from chunkrl.algos.train_logging import ppo_scalars
    from chunkrl.envs import get_suite

    policy = MLPChunkPolicy(MLPPolicyConfig(obs_dim=3, action_dim=2, chunk_size=2))
    ac = ActorCritic(policy)
    parts = SimpleNamespace(
        ac=ac,
        opt=torch.optim.SGD(ac.parameters(), lr=0.1),
        buffer=DemoBuffer(obs_dim=3, horizon=2, action_dim=2, capacity=100),
        starts=Chain([FreshGoals()]),
    )
    batch = {"values": torch.zeros(4), "ret": torch.arange(4.0)}
    rollout = SimpleNamespace(env_steps=8, wall=1.0, sim_wall=0.5, sim_cpu=0.4)

    def end(stage, ret, source="fresh"):
        e = np.zeros((1, 3))
        return EpisodeEnd(0, Start(1, source), False, 1, e, e[:, :2], False, ret, stage)

    ends = [end(2, 1.0), end(4, 3.0), end(1, 9.0, source="demo")]  # demo starts: not counted
    args = ({}, batch, rollout, ends, parts, 16.0, ("a",))
    staged = ppo_scalars(*args, staged=True)
    assert staged["train/max_stage"] == 3.0 and staged["train/episode_return"] == 2.0
    assert "train/max_stage" not in ppo_scalars(*args, staged=False)
    assert get_suite("aloha/insertion").reward_stages == 4
    assert get_suite("metaworld/mt10").reward_stages == get_suite("pusht/pusht").reward_stages == 0
