"""The reshaped PPO code reproduces a run recorded before it was reshaped, bit for bit
(tests/invariance.py records it; re-record only for an intended change of behaviour)."""

import json

from invariance import EXPECTED, record

from chunkrl.algos import PPOConfig, finetune


def run_fixture(init, demos, run_dir):
    """MT10, 2 iterations, adaptive task sampling, goal replay and demo starts on."""
    cfg = PPOConfig(
        init=init,
        demos=demos,
        run_dir=run_dir,
        envs_per_task=1,
        max_envs_per_task=2,
        task_sampling="adaptive",
        num_workers=0,
        rollout_chunks=8,
        minibatch_size=64,
        bc_batch_size=64,
        bc_coef=0.1,
        bc_extra_steps=2,
        steps=500,
        train_episode_steps=16,
        buffer_windows="steps",
        value_task_heads=True,
        reward_mode="dense",
        reward_scale=0.01,
        success_bonus=10.0,
        anneal_lr=True,
        value_clip=None,
        goal_replay=0.5,
        demo_starts=0.5,
        demo_start_stride=3,
        warmup_steps=200,
        eval_every=0,
        final_eval_episodes=0,
        checkpoint_every=1,
        progress=False,
    )
    return finetune(cfg)


def test_reshaped_ppo_reproduces_the_recorded_run(tmp_path):
    expected = json.loads(EXPECTED.read_text())
    got = json.loads(json.dumps(record(tmp_path / "run", run_fixture)))
    assert got["env_steps"] == expected["env_steps"]
    assert got["goals"] == expected["goals"]
    for tag, points in expected["scalars"].items():
        assert got["scalars"][tag] == points, tag
    assert got["weights"] == expected["weights"]
