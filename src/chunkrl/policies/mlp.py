"""MLP chunk policy: `(obs with task one-hot) -> (h, action_dim)` in one forward pass."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from chunkrl.core.errors import ConfigError
from chunkrl.policies.base import ChunkPolicy, PolicyConfig
from chunkrl.policies.heads import mlp


@dataclass
class MLPPolicyConfig(PolicyConfig):
    hidden: tuple[int, ...] = (256, 256, 256)
    """Widths of the hidden layers."""

    def validate(self) -> None:
        super().validate()
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError(f"policy.hidden must be positive widths, got {self.hidden}")


class MLPChunkPolicy(ChunkPolicy):
    family = "mlp"
    config_cls = MLPPolicyConfig

    def __init__(self, config: MLPPolicyConfig):
        super().__init__(config)
        self.net = mlp(self.input_dim, config.hidden, config.chunk_size * config.action_dim)

    def mean_chunk(self, obs_in: torch.Tensor) -> torch.Tensor:
        return self.net(obs_in).view(-1, self.config.chunk_size, self.config.action_dim)
