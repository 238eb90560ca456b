"""Chunk policies (one module per family), the actor-critic wrapper RL trains, checkpoints."""

from chunkrl.policies.act import ACTPolicy, ACTPolicyConfig
from chunkrl.policies.actor_critic import ActorCritic
from chunkrl.policies.base import ChunkPolicy, PolicyConfig
from chunkrl.policies.checkpoint import (
    FAMILIES,
    build_policy,
    load_actor_critic,
    load_policy,
    register_family,
    save_policy,
)
from chunkrl.policies.diffusion import DiffusionPolicy, DiffusionPolicyConfig
from chunkrl.policies.heads import GaussianChunkHead, ValueHead
from chunkrl.policies.mlp import MLPChunkPolicy, MLPPolicyConfig

__all__ = [
    "ACTPolicy",
    "ACTPolicyConfig",
    "FAMILIES",
    "ActorCritic",
    "ChunkPolicy",
    "DiffusionPolicy",
    "DiffusionPolicyConfig",
    "GaussianChunkHead",
    "MLPChunkPolicy",
    "MLPPolicyConfig",
    "PolicyConfig",
    "ValueHead",
    "build_policy",
    "load_actor_critic",
    "load_policy",
    "register_family",
    "save_policy",
]

from chunkrl.core.plugins import load_plugins  # noqa: E402  (last: chunkrl's own families first)

load_plugins()
