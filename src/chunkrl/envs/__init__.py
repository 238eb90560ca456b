"""Environments: suites registered by name, reward wrappers, the chunk-stepping wrapper, and
the chunk vector env."""

from chunkrl.envs import aloha as _aloha  # noqa: F401  (registers the suite family)
from chunkrl.envs import metaworld as _metaworld  # noqa: F401  (registers the suite family)
from chunkrl.envs import pusht as _pusht  # noqa: F401  (registers the suite family)
from chunkrl.envs.chunked import ChunkedEnv, ChunkStep, discounted_sum
from chunkrl.envs.registry import (
    Suite,
    get_suite,
    gym_id,
    make_env,
    register_suite,
    space_sizes,
    task_env_fns,
    valid_env_names,
)
from chunkrl.envs.vector import HOLD, ChunkVecEnv, ResetSpec, VecChunkStep
from chunkrl.envs.wrappers import RewardShaping, TaskEnvWrapper

__all__ = [
    "ChunkStep",
    "ChunkVecEnv",
    "ChunkedEnv",
    "HOLD",
    "ResetSpec",
    "RewardShaping",
    "Suite",
    "TaskEnvWrapper",
    "VecChunkStep",
    "discounted_sum",
    "get_suite",
    "gym_id",
    "make_env",
    "register_suite",
    "space_sizes",
    "task_env_fns",
    "valid_env_names",
]

from chunkrl.core.plugins import load_plugins  # noqa: E402  (last: chunkrl's own suites first)

load_plugins()
