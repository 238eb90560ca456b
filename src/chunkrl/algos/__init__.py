"""Training algorithms: behaviour cloning and chunk/action-level PPO with self-BC."""

from chunkrl.algos.advantages import chunk_gae
from chunkrl.algos.bc import BC_PRESETS, BCConfig, train_bc
from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.ppo import finetune
from chunkrl.algos.ppo_config import PRESETS as PPO_PRESETS
from chunkrl.algos.ppo_config import PPOConfig
from chunkrl.algos.run_dir import RunConfig
from chunkrl.algos.schedules import linear, ppo_weight

__all__ = [
    "BC_PRESETS",
    "BCConfig",
    "DemoBuffer",
    "PPOConfig",
    "PPO_PRESETS",
    "RunConfig",
    "chunk_gae",
    "finetune",
    "linear",
    "ppo_weight",
    "train_bc",
]
