"""MLP chunk policy: `(obs with task one-hot) -> (h, action_dim)` in one forward pass."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from chunkrl.core.errors import ConfigError
from chunkrl.policies.base import ChunkPolicy, PolicyConfig
from chunkrl.policies.heads import TaskHeads, mlp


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
        out = config.chunk_size * config.action_dim
        # with task heads the hidden layers are shared and the output layer is one per task
        self.net = mlp(self.input_dim, config.hidden, None if self.num_tasks else out)
        self.heads = TaskHeads(config.hidden[-1], out, self.num_tasks) if self.num_tasks else None

    def mean_chunk(self, obs_in: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        out = self.net(obs_in)
        if self.heads is not None:
            out = self.heads(out, task)
        return out.view(-1, self.config.chunk_size, self.config.action_dim)

    def task_head_layers(self) -> tuple[str, str]:
        return f"net.{len(self.net) - 1}", "heads"
