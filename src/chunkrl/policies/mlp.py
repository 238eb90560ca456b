"""MLP chunk policy: `(obs with task one-hot) -> (h, action_dim)` in one forward pass."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from chunkrl.core.errors import ConfigError
from chunkrl.policies.base import ChunkPolicy, PolicyConfig, masked_step_mean
from chunkrl.policies.checkpoint import register_family
from chunkrl.policies.heads import TaskHeads, mlp


@dataclass
class MLPPolicyConfig(PolicyConfig):
    hidden: tuple[int, ...] = (256, 256, 256)
    """Widths of the hidden layers."""
    loss: Literal["mse", "l1"] = "mse"
    """BC loss on the predicted chunk, in normalised action units."""

    def validate(self) -> None:
        super().validate()
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError(f"policy.hidden must be positive widths, got {self.hidden}")
        if self.loss not in ("mse", "l1"):
            raise ConfigError(f"policy.loss must be 'mse' or 'l1', got {self.loss!r}")


@register_family
class MLPChunkPolicy(ChunkPolicy):
    family = "mlp"
    config_cls = MLPPolicyConfig

    def __init__(self, config: MLPPolicyConfig):
        super().__init__(config)
        out = config.chunk_size * config.action_dim
        # with task heads the hidden layers are shared and the output layer is one per task
        self.net = mlp(self.input_dim, config.hidden, None if self.num_tasks else out)
        self.heads = TaskHeads(config.hidden[-1], out, self.num_tasks) if self.num_tasks else None

    def mean_chunk(self, obs_in: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        out = self.net(obs_in)
        if self.heads is not None:
            out = self.heads(out, task)
        return out.view(-1, self.config.chunk_size, self.config.action_dim)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Masked MSE or L1 between the predicted and the demonstrated chunk in normalised
        action units, averaged over the unpadded steps' action dimensions."""
        target = self.normalizer.normalize_actions(batch["actions"])
        pred = self.mean(batch["obs"])
        err = (pred - target).abs() if self.config.loss == "l1" else (pred - target) ** 2
        return masked_step_mean(err, batch["mask"])
