import gymnasium as gym
import numpy as np
import pytest

from chunkrl.core import EnvError
from chunkrl.envs import ChunkedEnv, ChunkVecEnv, discounted_sum, make_env, task_env_fns


class CountingEnv(gym.Env):
    """Reward i+1 at step i; terminates after `term_at` steps, truncates after `trunc_at`."""

    def __init__(self, term_at=None, trunc_at=100):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        self.term_at, self.trunc_at = term_at, trunc_at

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        term = self.term_at is not None and self.t >= self.term_at
        trunc = not term and self.t >= self.trunc_at
        return np.array([self.t], np.float32), float(self.t), term, trunc, {"success": term}


def test_chunked_env_discounted_sum_full_chunk():
    env = ChunkedEnv(CountingEnv(), chunk_size=4, gamma=0.5)
    env.reset()
    obs, r, term, trunc, info = env.step(np.zeros((4, 2)))
    assert info["steps"] == 4 and not term and not trunc
    np.testing.assert_allclose(info["rewards"], [1, 2, 3, 4])
    assert r == pytest.approx(1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4)
    assert obs[0] == 4


def test_chunked_env_stops_at_termination_mid_chunk():
    env = ChunkedEnv(CountingEnv(term_at=6), chunk_size=4, gamma=0.9)
    env.reset()
    env.step(np.zeros((4, 2)))
    step = env.step_chunk(np.zeros((4, 2)))
    assert step.steps == 2 and step.terminated and not step.truncated and step.success
    np.testing.assert_allclose(step.rewards, [5, 6])
    assert step.reward_sum == pytest.approx(5 + 0.9 * 6)


def test_chunked_env_truncation_mid_chunk():
    env = ChunkedEnv(CountingEnv(trunc_at=3), chunk_size=4)
    env.reset()
    step = env.step_chunk(np.zeros((4, 2)))
    assert step.steps == 3 and step.truncated and not step.terminated


def test_chunked_env_rejects_bad_shape():
    env = ChunkedEnv(CountingEnv(), chunk_size=4)
    env.reset()
    with pytest.raises(EnvError, match=r"shape \(n, 2\)"):
        env.step(np.zeros((4, 3)))


def test_discounted_sum():
    assert discounted_sum(np.array([1.0, 1.0, 1.0]), 0.5) == pytest.approx(1.75)


def test_unknown_env_lists_valid_names():
    with pytest.raises(EnvError, match="valid names: metaworld/mt10"):
        make_env("metaworld/nope-v3")
    with pytest.raises(EnvError, match="unknown env"):
        make_env("atari/pong")


def test_metaworld_seeded_goals_and_onehot():
    env = make_env("metaworld/mt10", task="push-v3")
    o1, _ = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    o3, _ = env.reset(seed=8)
    assert o1.shape == (49,)
    np.testing.assert_array_equal(o1, o2)
    assert not np.allclose(o1[36:39], o3[36:39]) or not np.allclose(o1[4:7], o3[4:7])
    assert np.abs(o1[36:39]).sum() > 0  # goal is observable
    np.testing.assert_array_equal(o1[39:], np.eye(10)[1])
    single = make_env("metaworld/push-v3")
    assert single.reset(seed=7)[0].shape == (39,)
    np.testing.assert_array_equal(single.reset(seed=7)[0], o1[:39])


def test_metaworld_multitask_env_picks_task():
    env = make_env("metaworld/mt10")
    obs, info = env.reset(seed=1, options={"task": "door-open-v3"})
    assert info["task"] == "door-open-v3" and obs[39 + 3] == 1


def test_metaworld_truncates_at_limit():
    env = ChunkedEnv(make_env("metaworld/reach-v3", max_episode_steps=6), chunk_size=4)
    env.reset(seed=0)
    env.step(np.zeros((4, 4)))
    step = env.step_chunk(np.zeros((4, 4)))
    assert step.steps == 2 and step.truncated and not step.terminated


def _rollout(venv, seeds, chunks):
    obs = [venv.reset(seeds)]
    outs = []
    for c in chunks:
        s = venv.step(c)
        obs.append(s.obs)
        outs.append(s)
    return np.stack(obs), outs


def test_vector_env_workers_match_in_process():
    fns = task_env_fns(
        "metaworld/mt10", ["reach-v3", "push-v3", "drawer-open-v3"], max_episode_steps=10
    )
    rng = np.random.default_rng(0)
    chunks = rng.uniform(-1, 1, (5, 3, 4, 4)).astype(np.float32)
    with ChunkVecEnv(fns, num_workers=0) as a, ChunkVecEnv(fns, num_workers=2) as b:
        oa, sa = _rollout(a, [1, 2, 3], chunks)
        ob, sb = _rollout(b, [1, 2, 3], chunks)
        assert a.tasks == b.tasks == ["reach-v3", "push-v3", "drawer-open-v3"]
    np.testing.assert_allclose(oa, ob)
    for x, y in zip(sa, sb):
        np.testing.assert_allclose(x.reward_sum, y.reward_sum)
        np.testing.assert_array_equal(x.steps, y.steps)
    # 10-step limit with 4-step chunks: the 3rd chunk is cut to 2 steps and auto-resets
    third = sa[2]
    np.testing.assert_array_equal(third.steps, [2, 2, 2])
    assert third.truncated.all() and (third.episode_length == 10).all()
    assert not np.allclose(third.final_obs, third.obs)  # obs is the new episode's first
    # step_obs: the obs each action was taken in, matching a single env stepped by hand
    env = fns[0]()
    o, _ = env.reset(seed=1)
    for c in range(2):
        for j in range(4):
            np.testing.assert_allclose(sa[c].step_obs[0, j], o, rtol=1e-6)
            o, *_ = env.step(chunks[c, 0, j])
    np.testing.assert_array_equal(third.step_obs[:, 2:], 0)  # past the steps that ran
    env.close()


def test_vector_env_auto_resets_on_the_goals_the_caller_picks():
    fns = task_env_fns("metaworld/mt10", ["reach-v3", "push-v3"], max_episode_steps=4)
    with ChunkVecEnv(fns, num_workers=2) as venv:
        venv.reset([1, 2])
        # env 0 restarts on goal 77, env 1 (-1) draws its own goal as before
        s = venv.step(np.zeros((2, 4, 4)), reset_seeds=np.array([77, -1]))
        assert s.truncated.all()
        with pytest.raises(EnvError, match="reset_seeds"):
            venv.step(np.zeros((2, 4, 4)), reset_seeds=np.array([1]))
    env = fns[0]()
    expected, _ = env.reset(seed=77)
    np.testing.assert_allclose(s.obs[0], expected)
    env.close()
    env = fns[1]()
    assert not np.allclose(s.obs[1][36:39], env.reset(seed=77)[0][36:39])
    env.close()


def test_demo_start_replays_a_demos_first_actions_before_the_episode():
    fns = task_env_fns("metaworld/mt10", ["push-v3", "reach-v3"], max_episode_steps=4)
    actions = np.random.default_rng(0).uniform(-1, 1, (6, 4)).astype(np.float32)
    longer = task_env_fns("metaworld/mt10", ["push-v3"], max_episode_steps=10)[0]()
    longer.reset(seed=5)
    for a in actions:
        expected, *_ = longer.step(a)  # the state six demo actions reach
    longer.close()
    env = fns[0]()
    start, _ = env.reset(seed=5, options={"replay_actions": actions})
    np.testing.assert_allclose(start, expected)
    truncs = [env.step(np.zeros(4, np.float32))[3] for _ in range(4)]
    assert truncs == [False, False, False, True]  # the limit counts from after the replay
    env.close()
    with ChunkVecEnv(fns, num_workers=2) as venv:
        venv.reset([1, 2])
        s = venv.step(
            np.zeros((2, 4, 4)),
            reset_seeds=np.array([5, 9]),
            reset_prefixes={0: actions},  # env 0's next episode starts from the demo state
        )
        assert s.truncated.all()
        np.testing.assert_allclose(s.obs[0], expected)
        reach = fns[1]()
        np.testing.assert_allclose(s.obs[1], reach.reset(seed=9)[0])  # env 1: a plain reset
        reach.close()
        again = venv.reset_envs([0], [5], {0: actions})
        np.testing.assert_allclose(again[0], expected)


def test_vector_env_partial_lengths_and_inactive():
    fns = task_env_fns("metaworld/mt10", ["reach-v3", "push-v3"])
    with ChunkVecEnv(fns, num_workers=0, autoreset=False) as venv:
        o0 = venv.reset([0, 0])
        s = venv.step(np.zeros((2, 4, 4)), lengths=np.array([1, 3]), active=np.array([True, False]))
        np.testing.assert_array_equal(s.steps, [1, 0])
        np.testing.assert_array_equal(s.obs[1], o0[1])
        assert s.sim_seconds[0] > 0 and s.sim_seconds[1] == 0  # the idle env simulated nothing


class SlowEnv(CountingEnv):
    """Each step sleeps `dt`: a simulator whose time is known."""

    def __init__(self, dt):
        super().__init__()
        self.dt = dt

    def step(self, action):
        import time

        time.sleep(self.dt)
        return super().step(action)


def test_vector_env_reports_the_busiest_workers_simulator_time():
    """`sim_wall` is the busiest worker's simulation time in the call: the envs of one
    worker add up, the workers run side by side."""
    fns = [lambda: SlowEnv(0.004)] * 2 + [lambda: SlowEnv(0.001)] * 2
    with ChunkVecEnv(fns, num_workers=2) as venv:
        venv.reset()
        s = venv.step(np.zeros((4, 5, 2)))
    assert s.sim_seconds[:2].min() >= 0.02 and s.sim_seconds[2:].max() < 0.02
    assert s.sim_wall == pytest.approx(s.sim_seconds[:2].sum())
    assert s.select(np.array([2, 3])).sim_wall == s.sim_wall


def test_reward_modes_and_success_bonus():
    from chunkrl.eval import ScriptedPolicy

    expert = ScriptedPolicy("metaworld/mt10")
    rewards = {}
    for kw in (
        {},
        {"reward_mode": "sparse"},
        {"reward_scale": 0.01, "success_bonus": 10.0},
        {"reward_scale": 0.01, "success_bonus": 10.0, "step_penalty": 0.05},
    ):
        env = make_env("metaworld/mt10", task="drawer-close-v3", **kw)
        obs, _ = env.reset(seed=3)
        rs, dense = [], []
        for _ in range(200):
            obs, r, term, trunc, info = env.step(expert.predict(obs)[0, 0])
            rs.append(r)
            dense.append(info["dense_reward"])
            if term or trunc:
                break
        assert term and info["success"]
        rewards[len(rewards)] = (np.array(rs), np.array(dense))
    dense_r, _ = rewards[0]
    sparse_r, _ = rewards[1]
    scaled_r, raw = rewards[2]
    np.testing.assert_allclose(dense_r, raw)
    np.testing.assert_array_equal(sparse_r, np.eye(len(sparse_r))[-1])  # 1 on the success step
    np.testing.assert_allclose(scaled_r[:-1], 0.01 * raw[:-1], rtol=1e-6)
    assert scaled_r[-1] == pytest.approx(0.01 * raw[-1] + 10.0)
    penalised_r, _ = rewards[3]  # the same deterministic episode, every step 0.05 cheaper
    np.testing.assert_allclose(penalised_r, scaled_r - 0.05, rtol=1e-6, atol=1e-7)
    with pytest.raises(EnvError, match="reward_mode"):
        make_env("metaworld/reach-v3", reward_mode="shaped")
    with pytest.raises(EnvError, match="step_penalty"):
        make_env("metaworld/reach-v3", step_penalty=-0.1)


def test_progress_reward_is_the_discounted_change_of_the_dense_reward():
    from chunkrl.eval import ScriptedPolicy

    expert = ScriptedPolicy("metaworld/mt10")

    def episode(**kw):
        env = make_env("metaworld/mt10", task="drawer-close-v3", **kw)
        rs, dense = [], []
        for seed in (3, 4):  # the second reset must forget the first episode's last reward
            obs, _ = env.reset(seed=seed)
            rs.append([])
            dense.append([])
            for _ in range(200):
                obs, r, term, trunc, info = env.step(expert.predict(obs)[0, 0])
                rs[-1].append(r)
                dense[-1].append(info["dense_reward"])
                if term or trunc:
                    break
            assert term
        return [np.array(x) for x in rs], [np.array(x) for x in dense]

    (r, r2), (d, d2) = episode(reward_mode="progress", shaping_gamma=0.9, success_bonus=5.0)
    assert r[0] == pytest.approx(-0.1 * d[0]) and r2[0] == pytest.approx(-0.1 * d2[0])
    np.testing.assert_allclose(r[1:-1], 0.9 * d[1:-1] - d[:-2], rtol=1e-5, atol=1e-6)
    assert r[-1] == pytest.approx(0.9 * d[-1] - d[-2] + 5.0)
    # undiscounted, it telescopes: the episode pays the last shaped reward minus the first
    (r, _), (d, _) = episode(reward_mode="progress", shaping_gamma=1.0, reward_scale=0.5)
    assert r.sum() == pytest.approx(0.5 * (d[-1] - d[0]), abs=1e-4)
    assert d[-1] > d[0] + 1  # the expert made progress: the test is not about zeros
    with pytest.raises(EnvError, match="shaping_gamma"):
        make_env("metaworld/reach-v3", reward_mode="progress", shaping_gamma=0.0)


class SucceedsFromEnv(CountingEnv):
    """Succeeds at every step from `from_step` on without terminating."""

    def __init__(self, from_step, trunc_at):
        super().__init__(trunc_at=trunc_at)
        self.from_step = from_step

    def step(self, action):
        obs, r, term, trunc, _ = super().step(action)
        return obs, r, term, trunc, {"success": self.t >= self.from_step}


def test_vector_env_reports_the_first_success_of_an_episode_that_goes_on():
    with ChunkVecEnv([lambda: SucceedsFromEnv(6, 10), lambda: SucceedsFromEnv(99, 10)]) as venv:
        venv.reset()
        for _ in range(3):
            s = venv.step(np.zeros((2, 4, 2)))
    assert s.truncated.all() and (s.episode_length == 10).all()
    np.testing.assert_array_equal(s.episode_success, [True, False])
    np.testing.assert_array_equal(s.episode_first_success, [6, 0])
