import contextlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

from chunkrl.core import ConfigError, EnvError
from chunkrl.envs import (
    ChunkedEnv,
    ChunkVecEnv,
    ResetSpec,
    RewardShaping,
    Suite,
    discounted_sum,
    get_suite,
    make_env,
    task_env_fns,
    valid_env_names,
)
from chunkrl.envs import registry as env_registry
from chunkrl.experts import ScriptedPolicy


class CountingEnv(gym.Env):
    """Reward i+1 at step i; terminates after `term_at` steps, truncates after `trunc_at`."""

    def __init__(self, term_at=None, trunc_at=100):
        self.task, self.task_index = "a", 0  # step 3: which task of the suite this env is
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
    assert (env.task, env.task_index) == ("a", 0)  # still looks like a task env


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
    with pytest.raises(EnvError, match="valid names: aloha/transfer_cube, metaworld/mt10"):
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


@pytest.mark.parametrize("task", get_suite("metaworld/mt10").tasks)
def test_metaworld_fast_paths_give_metaworlds_own_bits(task):
    """The expert with noise (grasps, contacts, the object turning, resets) on the sped-up env
    and on MetaWorld's own code: every observation, reward and info the same."""
    from chunkrl.envs.metaworld_speed import as_shipped
    from chunkrl.experts.metaworld import MetaWorldExpert

    def trajectory(shipped: bool) -> list:
        env, expert = make_env("metaworld/mt10", task=task), MetaWorldExpert(task)
        rng, steps, mw = np.random.default_rng(0), [], env.unwrapped._env
        with as_shipped(mw) if shipped else contextlib.nullcontext():
            obs, _ = env.reset(seed=7)
            for i in range(240):
                noise = rng.normal(0.0, 0.3, 4) if i % 60 < 45 else rng.uniform(-1, 1, 4)
                obs, reward, term, trunc, info = env.step(expert.act(obs) + noise)
                grasped = mw.touching_main_object if task in ("push-v3", "pick-place-v3") else 0
                steps.append((obs, reward, type(reward), info, grasped))
                if term or trunc or i % 60 == 59:  # resets: MetaWorld's and ours
                    obs, info = env.reset(seed=8 + i)
                    steps.append((obs, 0.0, float, info, 0))
        return steps

    fast, shipped = trajectory(False), trajectory(True)
    for (o1, r1, *rest1), (o2, r2, *rest2) in zip(fast, shipped, strict=True):  # bytes: -0.0, NaN
        assert o1.tobytes() == o2.tobytes() and np.float64(r1).tobytes() == np.float64(r2).tobytes()
        assert rest1 == rest2
    if task in ("push-v3", "pick-place-v3"):  # the contact path ran both ways
        assert 0 < sum(step[-1] for step in fast) < len(fast)


def test_a_sped_up_metaworld_env_pickles_copies_and_is_freed_as_metaworlds_is():
    import copy
    import gc
    import pickle
    import weakref

    from chunkrl.envs.metaworld_speed import FAST_PATHS, as_shipped

    mw = make_env("metaworld/mt10", task="push-v3").unwrapped._env
    for clone in (pickle.loads(pickle.dumps(mw)), copy.deepcopy(mw)):
        assert all(getattr(clone, name).__reduce__()[1][0] is clone for name in FAST_PATHS)
        clone.reset()
        assert clone.step(np.zeros(4))[0].shape == (39,)
    with as_shipped(mw):  # an env built inside stays as MetaWorld ships it
        from scipy.spatial.transform import Rotation

        inner = make_env("metaworld/mt10", task="reach-v3").unwrapped._env
        assert not any(name in inner.__dict__ for name in FAST_PATHS)
        assert sys.modules["metaworld.envs.sawyer_reach_v3"].Rotation is Rotation
    gc.disable()  # no cycle through the fast paths: the env goes when its last user does
    try:
        env = make_env("metaworld/mt10", task="pick-place-v3")
        alive = weakref.ref(env.unwrapped._env)
        del env
        assert alive() is None
    finally:
        gc.enable()


def test_fast_quaternion_is_scipys_and_leaves_the_rest_to_scipy():
    from scipy.spatial.transform import Rotation

    from chunkrl.envs.metaworld_speed import ROTATION, quaternion_of_rotation

    for m in Rotation.random(2000, random_state=0).as_matrix():  # every branch of the method
        assert np.array_equal(ROTATION.from_matrix(m).as_quat(), Rotation.from_matrix(m).as_quat())
    skewed = np.diag([1.0, 1.0, 1.0 + 1e-9])  # scipy orthogonalises it; so do we, through scipy
    assert quaternion_of_rotation(skewed) is None
    assert np.array_equal(
        ROTATION.from_matrix(skewed).as_quat(), Rotation.from_matrix(skewed).as_quat()
    )
    assert quaternion_of_rotation(np.full((3, 3), np.nan)) is None
    assert quaternion_of_rotation(-np.eye(3)) is None  # scipy refuses it, and says why
    with pytest.raises(ValueError, match="determinant"):
        ROTATION.from_matrix(-np.eye(3))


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
        # env 0 restarts on goal 77, env 1 (None) draws its own goal as before
        s = venv.step(np.zeros((2, 4, 4)), next_reset=[ResetSpec(seed=77), None])
        assert s.truncated.all()
        with pytest.raises(EnvError, match="next_reset must have one entry per env"):
            venv.step(np.zeros((2, 4, 4)), next_reset=[ResetSpec(seed=1)])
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
            # env 0's next episode starts from the demo state, env 1's from a plain reset
            next_reset=[ResetSpec(seed=5, replay_actions=actions), ResetSpec(seed=9)],
        )
        assert s.truncated.all()
        np.testing.assert_allclose(s.obs[0], expected)
        reach = fns[1]()
        np.testing.assert_allclose(s.obs[1], reach.reset(seed=9)[0])  # env 1: a plain reset
        reach.close()
        again = venv.reset_envs([0, 1], [ResetSpec(5, actions), 9])  # an int is a seed
        np.testing.assert_allclose(again[0], expected)
        np.testing.assert_allclose(again[1], s.obs[1])


def test_push_t_replays_a_start_and_an_env_that_ignores_replay_is_refused():
    env = make_env("pusht/pusht")
    actions = np.random.default_rng(0).uniform(100, 400, (30, 2))
    env.reset(seed=5)
    for a in actions:
        expected, *_ = env.step(a)
    start, info = env.reset(seed=5, options={"replay_actions": actions})
    np.testing.assert_allclose(start, expected)
    assert info["replayed_steps"] == 30 and env.reset(seed=5)[1]["replayed_steps"] == 0
    env.close()
    # CountingEnv ignores the option: its demo starts would be plain episodes, mislabelled
    with ChunkVecEnv([CountingEnv], num_workers=0) as venv:
        venv.reset([0])
        with pytest.raises(EnvError, match=r"CountingEnv did not replay a start's actions"):
            venv.reset_envs([0], [ResetSpec(5, np.zeros((3, 2)))])
        venv.reset_envs([0], [ResetSpec(5)])  # without a replay it is fine


def test_vector_env_steps_beside_never_reset_envs_and_checks_lengths_and_next_resets():
    fns = [lambda: CountingEnv(trunc_at=3)] * 4
    with ChunkVecEnv(fns, num_workers=2) as venv:  # worker 0's first env is never reset
        venv.reset_envs([1, 3], [0, 0])
        s = venv.step(np.zeros((4, 2, 2)), active=np.array([False, True, False, True]))
        np.testing.assert_array_equal(s.steps, [0, 2, 0, 2])
        np.testing.assert_array_equal(s.obs[:, 0], [0, 2, 0, 2])
        for lengths in ([1, 0, 1, 1], [1, -1, 1, 1], [1, 3, 1, 1], [2, 2]):
            with pytest.raises(EnvError, match=r"lengths must be \(4,\) with 1..2 actions"):
                venv.step(np.zeros((4, 2, 2)), lengths=np.array(lengths))
        # an int in next_reset is a seed (0 included), as in reset_envs
        s = venv.step(
            np.zeros((4, 2, 2)),
            active=np.array([False, True, False, True]),
            next_reset=[None, 0, None, 7],
        )
        assert s.truncated[1] and s.truncated[3]


class _FilmedEnv(CountingEnv):
    def render(self):
        return np.full((2, 2, 3), self.t, np.uint8)  # a frame shows the step it follows


def test_a_video_begins_with_the_episodes_first_frame():
    with ChunkVecEnv([lambda: _FilmedEnv(trunc_at=5)], num_workers=0) as venv:
        venv.reset_envs([0], [0])
        first = venv.step(np.zeros((1, 3, 2)), render=[0]).frames[0]
        then = venv.step(np.zeros((1, 3, 2)), render=[0]).frames[0]  # truncates at step 5
    assert [int(f[0, 0, 0]) for f in first] == [0, 1, 2, 3]  # the reset, then each step
    assert [int(f[0, 0, 0]) for f in then] == [4, 5]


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
    worker add up, the workers run side by side. The fast envs' 5 ms leave 45 ms for a
    loaded machine's late wake-ups (20 ms of slack failed beside a training run)."""
    fns = [lambda: SlowEnv(0.01)] * 2 + [lambda: SlowEnv(0.001)] * 2
    with ChunkVecEnv(fns, num_workers=2) as venv:
        venv.reset()
        s = venv.step(np.zeros((4, 5, 2)))
    assert s.sim_seconds[:2].min() >= 0.05 and s.sim_seconds[2:].max() < 0.05
    assert s.sim_wall == pytest.approx(s.sim_seconds[:2].sum())
    assert s.select(np.array([2, 3])).sim_wall == s.sim_wall
    # sleeping is not simulating: CPU time counts only what the env computed
    assert s.sim_cpu_seconds[:2].max() < 0.5 * s.sim_seconds[:2].min()
    assert s.sim_cpu == pytest.approx(max(s.sim_cpu_seconds[:2].sum(), s.sim_cpu_seconds[2:].sum()))


def test_reward_shaping_wrapper_pays_the_formula_bit_for_bit():
    """`(success if sparse else dense) * scale`, plus the bonus on the
    terminating step, computed on the env's own reward object in that order (the recorded PPO
    fixture depends on it: MetaWorld's drawer-close pays float32 rewards on some steps)."""
    expert = ScriptedPolicy("metaworld/mt10")
    cases = (
        {"reward_mode": "sparse"},
        {"reward_scale": 0.01, "success_bonus": 10.0},
        {"reward_mode": "dense", "reward_scale": 0.01, "success_bonus": 10.0},
        {"reward_mode": "sparse", "reward_scale": 3.0, "success_bonus": 1.0},
    )
    plain = make_env("metaworld/mt10", task="drawer-close-v3")
    assert not isinstance(plain, RewardShaping)  # no reward keywords: no wrapper
    for kw in cases:
        env = make_env("metaworld/mt10", task="drawer-close-v3", **kw)
        obs, _ = env.reset(seed=3)
        plain.reset(seed=3)
        raw_types = set()
        for _ in range(200):
            action = expert.predict(obs)[0, 0]
            obs, r, term, trunc, info = env.step(action)
            _, raw, *_, raw_info = plain.step(action)
            raw_types.add(type(raw))
            assert raw_info["dense_reward"] == info["dense_reward"] == float(raw)
            base = float(info["success"]) if kw.get("reward_mode") == "sparse" else raw
            expected = base * kw.get("reward_scale", 1.0)
            if term:
                expected += kw.get("success_bonus", 0.0)
            assert type(r) is float and r == float(expected), kw
            if term or trunc:
                break
        assert term and info["success"]  # the expert solves it: the bonus was paid
        assert np.float32 in raw_types  # the precision case is exercised
        env.close()
    plain.close()
    with pytest.raises(EnvError, match="reward_mode"):
        make_env("metaworld/reach-v3", reward_mode="shaped")
    with pytest.raises(EnvError, match="reward_mode"):
        make_env("metaworld/reach-v3", reward_mode="progress")  # dropped: measured useless
    with pytest.raises(EnvError, match="step_penalty"):  # dropped: faster, less successful
        make_env("metaworld/reach-v3", step_penalty=0.1)


def test_reward_wrapper_forwards_what_the_vector_env_reads():
    """gymnasium 1.x wrappers forward no unknown attributes: ours forward the task ones."""
    env = make_env("metaworld/mt10", task="push-v3", reward_mode="sparse")
    env.reset(seed=11)
    assert (env.task, env.task_index, env.goal_seed) == ("push-v3", 1, 11)
    env.close()
    bare = CountingEnv()
    del bare.task, bare.task_index  # an env without them: getattr's default still works
    assert getattr(RewardShaping(bare), "task", None) is None
    fns = task_env_fns("metaworld/mt10", ["window-close-v3", "push-v3"], reward_scale=0.5)
    with ChunkVecEnv(fns) as venv:
        assert venv.tasks == ["window-close-v3", "push-v3"]
        np.testing.assert_array_equal(venv.task_indices, [9, 1])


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


def test_suite_registry_takes_a_new_family(monkeypatch):
    """A family registers a prefix, a resolver and an env constructor; nothing else changes."""
    monkeypatch.setattr(env_registry, "_FAMILIES", dict(env_registry._FAMILIES))

    def make(suite, task_index, max_episode_steps=100, **kw):
        return CountingEnv(trunc_at=max_episode_steps, **kw)  # collect, finetune, eval pass it

    @env_registry.register_suite("counting", make=make, names=lambda: ["counting/a"])
    def resolve(rest):
        if rest != "a":
            raise env_registry.unknown_env(f"counting/{rest}")
        return Suite("counting/a", ("a",), False, 100, obs_slices={"t": (0, 1)})

    assert "counting/a" in valid_env_names() and "metaworld/mt10" in valid_env_names()
    env = make_env("counting/a", task="a", max_episode_steps=3, reward_scale=2.0)
    env.reset()
    assert env.step(np.zeros(2))[1] == 2.0  # CountingEnv pays 1, scaled by the wrapper
    with pytest.raises(EnvError, match="unknown env 'counting/b'"):
        get_suite("counting/b")
    with pytest.raises(EnvError, match="registered twice"):
        env_registry.register_suite("counting", make=make, names=lambda: [])(resolve)
    # and it has a gymnasium id
    env = gym.make("chunkrl/counting-a")
    assert env.reset()[0].shape == (1,)
    env.close()
    del gym.registry["chunkrl/counting-a"]


class _StillExpert:
    def act(self, obs):
        return np.zeros(2, np.float32)


class _NoSuccess(CountingEnv):
    def step(self, action):
        obs, r, term, trunc, _ = super().step(action)
        return obs, r, term, trunc, {}


class _NoTask(CountingEnv):
    def __init__(self, **kw):
        super().__init__(**kw)
        del self.task, self.task_index


def test_a_suite_env_that_breaks_the_contract_gets_a_one_line_error(monkeypatch, tmp_path):
    """docs/adding.md step 3: `info["success"]` on every step (else an evaluation counts
    0 % and `collect` failed on a KeyError), `task` and `task_index` attributes (else an
    evaluation failed on `KeyError: None`); a TypeError inside the env's own code is its
    traceback, not a "make_env" keyword error."""
    from chunkrl.data.collect import CollectConfig, collect_demos
    from chunkrl.experts import registry as expert_registry

    monkeypatch.setattr(env_registry, "_FAMILIES", dict(env_registry._FAMILIES))
    monkeypatch.setitem(expert_registry.EXPERTS, "faulty", lambda task, fixes: _StillExpert())
    kinds = {"nosuccess": _NoSuccess, "notask": _NoTask}

    def make(suite, task_index, max_episode_steps=100, **kw):
        if suite.name == "faulty/typeerror":
            return np.zeros(2) + "a"  # a bug in the env's code
        return kinds[suite.name.split("/")[1]](trunc_at=max_episode_steps, **kw)

    names = ["faulty/nosuccess", "faulty/notask", "faulty/typeerror"]

    @env_registry.register_suite("faulty", make=make, names=lambda: names)
    def resolve(rest):
        return Suite(f"faulty/{rest}", ("a",), False, 5)

    venv = ChunkVecEnv(task_env_fns("faulty/nosuccess"), num_workers=0)
    venv.reset(seeds=[0])
    with pytest.raises(EnvError, match=r"^_NoSuccess.step's info has no 'success' \(docs"):
        venv.step(np.zeros((1, 2, 2), np.float32))
    venv.close()
    out = tmp_path / "d.h5"
    with pytest.raises(EnvError, match=r"^_NoSuccess.step's info has no 'success'"):
        collect_demos(CollectConfig(env="faulty/nosuccess", out=out, episodes_per_task=1))
    with pytest.raises(EnvError, match=r"^_NoTask has no `task` and `task_index` attributes"):
        ChunkVecEnv(task_env_fns("faulty/notask"), num_workers=0)
    with pytest.raises(TypeError, match="ufunc"):
        make_env("faulty/typeerror")


PLUGIN = """
import gymnasium as gym
import numpy as np
from chunkrl.envs import Suite, register_suite
from chunkrl.policies import MLPChunkPolicy, register_family


class Still(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {"success": False}


@register_suite("plugged", make=lambda suite, i, **kw: Still(), names=lambda: ["plugged/a"])
def resolve(rest):
    return Suite("plugged/a", ("a",), False, 20)


@register_family
class Plugged(MLPChunkPolicy):
    family = "plugged-mlp"
"""


def test_suites_and_families_from_elsewhere_load_as_plugins(tmp_path):
    (tmp_path / "my_suites.py").write_text(PLUGIN)
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "CHUNKRL_PLUGINS": "my_suites"}
    code = (
        "import gymnasium as gym; from chunkrl.envs import valid_env_names;"
        "from chunkrl.policies import FAMILIES;"
        "print('plugged/a' in valid_env_names(), 'plugged-mlp' in FAMILIES,"
        " gym.make('chunkrl/plugged-a').reset()[0].shape)"
    )
    run = [sys.executable, "-c", code]
    r = subprocess.run(run, capture_output=True, text=True, env=env, timeout=120)
    assert r.stdout.split() == ["True", "True", "(2,)"], r.stderr
    env["CHUNKRL_PLUGINS"] = "my_suites,no_such_module"  # a broken plugin: chunkrl still loads
    code = "from chunkrl.envs import get_suite; get_suite('other/x')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert "chunkrl plugin no_such_module failed to import" in r.stderr
    assert "(plugins: no_such_module failed to import (ModuleNotFoundError" in r.stderr


def test_finetune_keeps_to_the_suites_episode_limits():
    from chunkrl.algos import PPO_PRESETS
    from chunkrl.algos.ppo_setup import eval_episode_steps, train_episode_steps

    cfg = PPO_PRESETS["mt10-500k"]
    assert (train_episode_steps(cfg, "metaworld/mt10"), eval_episode_steps(cfg, "pusht/pusht")) == (
        200,
        300,
    )
    long = replace(cfg, env=replace(cfg.env, episode_steps=2000))
    assert train_episode_steps(long, "aloha/insertion") == 400  # the suite's own, at most


def test_metaworld_suite_declares_its_observation_layout():
    suite = get_suite("metaworld/mt10")
    assert suite.obs_slices == {
        "hand": (0, 3),
        "object": (4, 7),
        "object2": (11, 14),
        "goal": (36, 39),
    }
    spec = suite.feature_spec("metaworld_relative")
    assert spec["pairs"][0] == ["object", "hand"] and spec["scale"] == 0.1
    spec["scale"] = 1.0  # a copy: the suite's own spec is untouched
    assert suite.feature_spec("metaworld_relative")["scale"] == 0.1
    assert suite.feature_spec("") == {}
    with pytest.raises(ConfigError, match="valid: '', 'metaworld_relative'"):
        suite.feature_spec("nope")
    assert get_suite("metaworld/push-v3").obs_slices == suite.obs_slices


def test_scripted_policy_reads_the_task_from_the_trailing_one_hot():
    mt10 = ScriptedPolicy("metaworld/mt10")
    env = make_env("metaworld/mt10", task="drawer-close-v3")
    obs, _ = env.reset(seed=3)
    assert mt10.predict(obs).shape == (1, 1, 4)
    expected = mt10.experts[5].act(obs)  # drawer-close-v3 is task 5
    np.testing.assert_array_equal(mt10.predict(obs)[0, 0], expected)
    single = ScriptedPolicy("metaworld/drawer-close-v3")
    np.testing.assert_array_equal(single.predict(obs[:39])[0, 0], expected)
    env.close()


def test_a_killed_worker_raises_one_clear_error():
    venv = ChunkVecEnv([CountingEnv] * 4, num_workers=2)
    venv.reset()
    venv.step(np.zeros((4, 2, 2)))
    pid = venv.worker_pid(1)
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(EnvError, match=rf"worker 1 \(pid {pid}\) died \(SIGKILL\)"):
        venv.step(np.zeros((4, 2, 2)))
    t0 = time.perf_counter()
    venv.close()
    assert time.perf_counter() - t0 < 3 and not any(p.is_alive() for p in venv._groups._procs)


def _running(pid: int) -> bool:
    """Alive and not a zombie (a container's PID 1 may never reap an orphan)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_workers_end_when_their_parent_is_killed():
    """SIGKILL (the OOM killer) runs no cleanup in the parent: the workers must notice."""
    code = (
        f"import os, signal, sys; sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
        "from test_envs import CountingEnv\n"
        "from chunkrl.envs import ChunkVecEnv\n"
        "venv = ChunkVecEnv([CountingEnv] * 4, num_workers=2)\n"
        "print(venv.worker_pid(0), venv.worker_pid(1), flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    pids = [int(x) for x in r.stdout.split()]
    assert len(pids) == 2, r.stderr
    deadline = time.perf_counter() + 15
    while any(_running(p) for p in pids) and time.perf_counter() < deadline:
        time.sleep(0.1)
    assert not any(_running(p) for p in pids)


def test_render_envs_draw_fast_frames_and_the_same_physics():
    """Rendering switches off only visual settings: the trajectory is bit-identical."""
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 4)).astype(np.float32)
    plain = make_env("metaworld/reach-v3")
    seen = make_env("metaworld/reach-v3", render_mode="rgb_array", width=64, height=48)
    a, b = [plain.reset(seed=4)[0]], [seen.reset(seed=4)[0]]
    for act in actions:
        a.append(plain.step(act)[0])
        b.append(seen.step(act)[0])
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    frame = seen.render()
    assert frame.shape == (48, 64, 3) and frame.std() > 0
    assert seen.unwrapped._env.model.vis.quality.shadowsize == 0
    assert plain.unwrapped._env.model.vis.quality.shadowsize > 0  # non-render envs untouched
    plain.close()
    seen.close()


def test_importing_policies_does_not_import_envs():
    code = (
        "import os, sys; import chunkrl.policies; "
        "assert 'chunkrl.envs' not in sys.modules, 'chunkrl.envs imported'; "
        "assert 'MUJOCO_GL' not in os.environ, 'MUJOCO_GL set'"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "EGL_PLATFORM")}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_importing_envs_sets_no_gl_environment_and_imports_no_torch():
    """MUJOCO_GL / EGL_PLATFORM are set only when an env renders; env workers (a Ray actor is
    a fresh process) do not pay torch's imports."""
    code = (
        "import os, sys; import chunkrl.envs, chunkrl.envs.ray_backend; "
        "assert 'MUJOCO_GL' not in os.environ; assert 'torch' not in sys.modules, 'torch imported'"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "EGL_PLATFORM")}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


@pytest.mark.parametrize("task", ["push-v3", "assembly-v3", "coffee-button-v3"])
def test_metaworld_perturb_moves_a_free_object_by_p_mm_or_refuses(task):
    """assembly-v3 observes a site beside its body (a push moved it 131 mm), coffee-button-v3
    writes the arm's joints: both refuse rather than push something else."""
    env = make_env("metaworld/mt50", task=task, perturb=1.0)
    env.reset(seed=1_000_000)
    inner = env.unwrapped._env
    before = inner._get_pos_objects()[:3].copy()
    try:
        if task != "push-v3":
            with pytest.raises(EnvError, match="not a free body placed where it is observed"):
                env.step(np.zeros(4, np.float32))
            np.testing.assert_array_equal(inner._get_pos_objects()[:3], before)  # left as it was
        else:
            env.step(np.zeros(4, np.float32))
            moved = (inner._get_pos_objects()[:3] - before) * 1000
            np.testing.assert_allclose(moved[:2], [1.0, 1.0], atol=0.05)
    finally:
        env.close()


def test_metaworld_perturb_moves_the_object_and_keeps_its_velocity():
    """MetaWorld's `_set_obj_xyz` zeroes the object's velocity: a push of almost nothing
    stopped a carried object every step (pick-place 1.00 -> 0.00 under a 1e-9 mm push)."""
    env = make_env("metaworld/mt50", task="pick-place-v3")
    try:
        env.reset(seed=4)
        inner = env.unwrapped._env
        inner.data.qvel[9:15] = [0.1, -0.2, 0.3, 1.0, 0.5, -0.5]
        before, vel = inner._get_pos_objects()[:3].copy(), inner.data.qvel.copy()
        for _ in range(2):  # the first push (which checks the object moved) and a later one
            env.unwrapped.perturb(1e-9)
            np.testing.assert_array_equal(inner.data.qvel, vel)
        np.testing.assert_allclose(inner._get_pos_objects()[:3], before, atol=1e-9)
    finally:
        env.close()


def test_metaworld_perturb_is_one_placing_a_step_bit_for_bit():
    """The first push's check places the object once, as every later push does: the same
    physics as one `_set_obj_xyz` a step (a second placing changed MuJoCo's warm start)."""
    pushed = make_env("metaworld/mt50", task="pick-place-v3", perturb=1.0)
    plain = make_env("metaworld/mt50", task="pick-place-v3")
    rng = np.random.default_rng(0)
    try:
        a, b = pushed.reset(seed=3)[0], plain.reset(seed=3)[0]
        inner = plain.unwrapped._env
        for _ in range(20):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            pos = np.array(inner._get_pos_objects()[:3], np.float64)
            pos[:2] += 1.0 / 1000.0
            qvel = inner.data.qvel.copy()
            inner._set_obj_xyz(pos)
            inner.data.qvel[:] = qvel
            a, b = pushed.step(action)[0], plain.step(action)[0]
            np.testing.assert_array_equal(a, b)
    finally:
        pushed.close()
        plain.close()


class FailsAtEnv(CountingEnv):
    """Raises inside its step at step `fail_at` (a simulator's own error)."""

    def __init__(self, fail_at):
        super().__init__()
        self.fail_at = fail_at

    def step(self, action):
        if self.t + 1 >= self.fail_at:
            raise ValueError("the simulator broke")
        return super().step(action)


def test_after_a_workers_error_the_next_call_gets_its_own_replies():
    """Worker 0 fails a step while worker 1 answers it: that answer must not be read as the
    reply to the next call (a reset returned step dicts, or a KeyError)."""
    fns = [lambda: FailsAtEnv(2), CountingEnv]
    with ChunkVecEnv(fns, num_workers=2, autoreset=False) as venv:
        venv.reset()
        with pytest.raises(EnvError, match="the simulator broke"):
            venv.step(np.zeros((2, 3, 2)))
        obs = venv.reset()
        np.testing.assert_array_equal(obs, np.zeros((2, 1)))
        s = venv.step(np.zeros((2, 1, 2)))  # both fresh: one step each, no stale reply
        np.testing.assert_array_equal(s.obs[:, 0], [1, 1])


def test_an_env_stepped_after_its_episode_ended_is_an_error_until_reset():
    with ChunkVecEnv([lambda: CountingEnv(trunc_at=2)], num_workers=0, autoreset=False) as venv:
        venv.reset()
        assert venv.step(np.zeros((1, 3, 2))).truncated[0]
        with pytest.raises(EnvError, match="stepped after its episode ended; reset it"):
            venv.step(np.zeros((1, 1, 2)))
        venv.reset()
        assert venv.step(np.zeros((1, 1, 2))).steps[0] == 1


def test_a_held_env_keeps_its_episode_for_a_workers_replay():
    """HOLD leaves an env at its episode's end: what a replacement worker replays is still
    that episode (its start and every chunk), not a start named "hold"."""
    from chunkrl.envs import HOLD

    with ChunkVecEnv([lambda: CountingEnv(trunc_at=3)], num_workers=0) as venv:
        venv._groups.restartable = True  # the tracking a Ray pool does
        venv.reset([7])
        venv.step(np.zeros((1, 2, 2)), next_reset=[HOLD])
        venv.step(np.zeros((1, 2, 2)), next_reset=[HOLD])  # the episode ends, held
        assert venv._episode_start[0].seed == 7 and len(venv._episode_chunks[0]) == 2


def test_a_task_is_named_or_indexed_by_any_integer():
    suite = get_suite("metaworld/mt10")
    by_name = make_env("metaworld/mt10", task="push-v3")
    by_index = make_env("metaworld/mt10", task=np.int64(suite.tasks.index("push-v3")))
    assert by_name.task == by_index.task == "push-v3"
    by_name.close(), by_index.close()
    with pytest.raises(EnvError, match=r"task index 10 outside \[0, 10\) for metaworld/mt10"):
        make_env("metaworld/mt10", task=10)
    with pytest.raises(EnvError, match="task 'push' not in metaworld/mt10"):
        make_env("metaworld/mt10", task="push")
