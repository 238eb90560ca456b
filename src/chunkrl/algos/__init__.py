"""Training algorithms: behaviour cloning and chunk/action-level PPO with self-BC."""

from chunkrl.algos.advantages import chunk_gae, td_targets
from chunkrl.algos.bc import BCConfig, bc_loss, train_bc
from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.ppo import PPOConfig, finetune
from chunkrl.algos.schedules import decayed, linear, ppo_weight

__all__ = [
    "BCConfig",
    "DemoBuffer",
    "PPOConfig",
    "bc_loss",
    "chunk_gae",
    "decayed",
    "finetune",
    "linear",
    "ppo_weight",
    "td_targets",
    "train_bc",
]
