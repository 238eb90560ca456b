"""Every registered suite is a well-behaved gymnasium env and is reachable by gymnasium.make."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from chunkrl.envs import gym_id, make_env, valid_env_names

# What check_env says of every robot suite, by design: unbounded observations (joint
# velocities, positions) and action spaces in the simulator's units (ALOHA joints, Push-T px).
ACCEPTED_WARNINGS = (
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
    "we recommend using a symmetric and normalized space",
)


def _checked(env, wrapped: bool = False) -> list[str]:
    """check_env's warnings on `env`, less the accepted ones (it raises on a real fault);
    `wrapped`: chunkrl's wrappers are on purpose, so their notice is accepted too."""
    accepted = ACCEPTED_WARNINGS + (("is different from the unwrapped version",) if wrapped else ())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    env.close()
    messages = [str(w.message) for w in caught]
    return [m for m in messages if not any(a in m for a in accepted)]


@pytest.mark.parametrize("name", valid_env_names())
def test_every_suite_passes_check_env(name):
    assert _checked(make_env(name)) == []


@pytest.mark.parametrize(
    "name, kwargs",
    [
        ("pusht/pusht", {"obs_frames": 3, "perturb": 2.0}),
        ("metaworld/mt10", {"task": "push-v3", "reward_mode": "sparse", "perturb": 1.0}),
        ("aloha/insertion", {"obs_frames": 2}),
    ],
)
def test_wrapped_suites_pass_check_env(name, kwargs):
    task = kwargs.pop("task", None)
    assert _checked(make_env(name, task=task, **kwargs), wrapped=True) == []


def test_every_suite_is_reachable_through_gymnasium_make():
    names = valid_env_names()
    assert all(gym_id(n) in gym.registry for n in names)
    assert gym_id("metaworld/push-v3") == "chunkrl/metaworld-push-v3"
    for name in ("metaworld/push-v3", "aloha/transfer_cube", "pusht/pusht"):
        env = gym.make(gym_id(name))
        ours = make_env(name)
        obs, _ = env.reset(seed=3)
        ref, _ = ours.reset(seed=3)
        np.testing.assert_array_equal(obs, ref)  # the same env, not a look-alike
        step = env.step(env.action_space.sample())
        assert step[0].shape == env.observation_space.shape
        # SB3's Monitor and EvalCallback read success as `is_success`
        assert step[4]["is_success"] is step[4]["success"]
        env.close()
        ours.close()
    # make_env's keywords pass through gymnasium.make
    env = gym.make(gym_id("metaworld/mt10"), task="reach-v3", obs_frames=2)
    assert env.observation_space.shape == (2 * 49,)
    env.close()
