"""Foundations every layer may import: errors, seeding, atomic file writes, config checks."""

from chunkrl.core.errors import (
    CheckpointError,
    ChunkRLError,
    ConfigError,
    DatasetError,
    EnvError,
    NonFiniteError,
    TrainingError,
    WorkerDiedError,
)
from chunkrl.core.io import WriteBehind, atomic_write_bytes, atomic_write_json, read_json
from chunkrl.core.seeding import EVAL_SEED_BASE, rng_state, seed_everything, set_rng_state

__all__ = [
    "EVAL_SEED_BASE",
    "CheckpointError",
    "ChunkRLError",
    "ConfigError",
    "DatasetError",
    "EnvError",
    "NonFiniteError",
    "TrainingError",
    "WorkerDiedError",
    "atomic_write_bytes",
    "WriteBehind",
    "atomic_write_json",
    "read_json",
    "rng_state",
    "seed_everything",
    "set_rng_state",
]
