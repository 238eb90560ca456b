"""The reshaped PPO code reproduces a run recorded before it was reshaped: bit for bit on the
CPU kind it was recorded on, and elsewhere the same env steps and goals with every loss and
weight sum within 1e-4 (another CPU's float kernels round otherwise).
tests/invariance.py records it; re-record only for an intended change of behaviour."""

import json
import math
import warnings

import pytest
from invariance import EXPECTED, cpu_kind, record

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


@pytest.mark.slow
def test_reshaped_ppo_reproduces_the_recorded_run(tmp_path):
    expected = json.loads(EXPECTED.read_text())
    got = json.loads(json.dumps(record(tmp_path / "run", run_fixture)))
    assert got["env_steps"] == expected["env_steps"]
    assert got["goals"] == expected["goals"]
    if got["cpu"] == expected["cpu"]:
        for tag, points in expected["scalars"].items():
            assert got["scalars"][tag] == points, tag
        assert got["weights"] == expected["weights"]
        return
    # a visible downgrade (`-ra` lists it), not a silent one
    where = f"recorded on {expected['cpu']}, running on {cpu_kind()}"
    warnings.warn(f"{where}: comparing within 1e-4", stacklevel=1)
    for tag, points in expected["scalars"].items():
        assert [p[0] for p in got["scalars"][tag]] == [p[0] for p in points], tag
        for (_, want), (_, value) in zip(points, got["scalars"][tag]):
            assert math.isclose(value, want, rel_tol=1e-4, abs_tol=1e-6), (tag, value, want)
    assert got["weights_sums"].keys() == expected["weights_sums"].keys()
    for name, (size, total, squares) in expected["weights_sums"].items():
        value = got["weights_sums"][name]
        assert value[0] == size, name
        # a sum can cancel to near 0: its tolerance scales with the tensor's size, not the sum
        assert math.isclose(value[1], total, abs_tol=1e-4 * math.sqrt(size * squares) + 1e-6), name
        assert math.isclose(value[2], squares, rel_tol=1e-4, abs_tol=1e-6), name
