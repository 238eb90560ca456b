"""Environments: factories by name, the chunk-stepping wrapper, and the chunk vector env."""

from chunkrl.envs.chunked import ChunkedEnv, ChunkStep, discounted_sum
from chunkrl.envs.registry import Suite, get_suite, make_env, task_env_fns, valid_env_names
from chunkrl.envs.vector import ChunkVecEnv, VecChunkStep

__all__ = [
    "ChunkStep",
    "ChunkVecEnv",
    "ChunkedEnv",
    "Suite",
    "VecChunkStep",
    "discounted_sum",
    "get_suite",
    "make_env",
    "task_env_fns",
    "valid_env_names",
]
