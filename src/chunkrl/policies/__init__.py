"""Chunk policies (one module per family), shared heads, and checkpoints."""

from chunkrl.policies.base import ChunkPolicy, PolicyConfig
from chunkrl.policies.checkpoint import (
    FAMILIES,
    build_policy,
    load_policy,
    load_tensors,
    save_policy,
    save_tensors,
)
from chunkrl.policies.heads import GaussianChunkHead, ValueHead
from chunkrl.policies.mlp import MLPChunkPolicy, MLPPolicyConfig

__all__ = [
    "FAMILIES",
    "ChunkPolicy",
    "GaussianChunkHead",
    "MLPChunkPolicy",
    "MLPPolicyConfig",
    "PolicyConfig",
    "ValueHead",
    "build_policy",
    "load_policy",
    "load_tensors",
    "save_policy",
    "save_tensors",
]
