"""The reshaped PPO code reproduces a run recorded before it was reshaped, bit for bit
(tests/invariance.py records it; re-record only for an intended change of behaviour)."""

import json

from invariance import EXPECTED, record

from chunkrl.algos import PPOConfig, RunConfig, finetune
from chunkrl.algos.ppo_config import (
    PPOCoreConfig,
    PPOEvalConfig,
    SelfBCConfig,
    StartsConfig,
    TrainEnvConfig,
)


def run_fixture(init, demos, run_dir):
    """MT10, 2 iterations, adaptive task sampling, goal replay and demo starts on."""
    cfg = PPOConfig(
        init=init,
        run=RunConfig(run_dir=run_dir, num_workers=0, checkpoint_every=1, progress=False),
        env=TrainEnvConfig(
            envs_per_task=1, max_envs_per_task=2, reschedule_every=1, episode_steps=16
        ),
        ppo=PPOCoreConfig(
            steps=500, rollout_chunks=8, minibatch_size=64, warmup_steps=200, value_clip=None
        ),
        bc=SelfBCConfig(demos=demos, batch_size=64, coef=0.1, extra_steps=2),
        starts=StartsConfig(goal_replay=0.5, demo_starts=0.5, demo_start_stride=3),
        eval=PPOEvalConfig(every=0, final_episodes=0),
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
