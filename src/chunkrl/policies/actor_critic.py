"""Any chunk policy as an actor-critic for RL.

`ActorCritic(policy)` adds what RL needs and no family has: a Gaussian exploration head whose
mean is the family's chunk, and a value head on the family's encoded observation. PPO sees
only this wrapper, so it trains an MLP, a frozen ACT or a diffusion sampler alike.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from chunkrl.core.errors import ConfigError
from chunkrl.policies.base import ChunkPolicy
from chunkrl.policies.heads import GaussianChunkHead, ValueHead

TRAINABLE = ("all", "heads")


class ActorCritic(nn.Module):
    """`policy` plus a Gaussian head and a value head.

    `trainable`: "all" trains the family's weights and both heads; "heads" freezes the
    family (log-std and value head train; the chunk mean stays the policy's own).
    `value_task_heads`: one value output layer per task, picked by the task one-hot the
    observation ends with (one entry per `policy.config.tasks`).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        init_log_std: float = -1.0,
        value_hidden: tuple[int, ...] = (256, 256),
        value_task_heads: bool = False,
        trainable: Literal["all", "heads"] = "all",
    ):
        super().__init__()
        cfg = policy.config
        if trainable not in TRAINABLE:
            raise ConfigError(f"trainable must be 'all' or 'heads', got {trainable!r}")
        if not value_hidden or any(w < 1 for w in value_hidden):
            raise ConfigError(f"value_hidden must be positive widths, got {value_hidden}")
        if value_task_heads and not 0 < len(cfg.tasks) < cfg.obs_dim:
            raise ConfigError(
                "value_task_heads needs an observation ending with a one-hot over the tasks; "
                f"got {len(cfg.tasks)} tasks for obs_dim {cfg.obs_dim}"
            )
        self.init_log_std = float(init_log_std)
        self.value_hidden = tuple(value_hidden)
        self.value_task_heads = value_task_heads
        self.trainable = trainable
        # registration order fixes named_parameters() (log-std, value head, policy), which
        # optimiser state and gradient clipping follow; only the value head draws from the RNG
        self.gaussian = GaussianChunkHead(cfg.chunk_size, cfg.action_dim, self.init_log_std)
        value_tasks = len(cfg.tasks) if value_task_heads else 0
        self.value_head = ValueHead(policy.input_dim, self.value_hidden, value_tasks)
        self.policy = policy
        if trainable == "heads":
            policy.requires_grad_(False)

    @property
    def config(self):
        return self.policy.config

    @property
    def normalizer(self):
        return self.policy.normalizer

    @property
    def chunk_size(self) -> int:
        return self.policy.chunk_size

    def settings(self) -> dict:
        """The constructor's arguments besides `policy` (saved in checkpoints)."""
        return {
            "init_log_std": self.init_log_std,
            "value_hidden": self.value_hidden,
            "value_task_heads": self.value_task_heads,
            "trainable": self.trainable,
        }

    def train(self, mode: bool = True) -> ActorCritic:
        super().train(mode)
        if self.trainable == "heads":
            self.policy.eval()  # frozen: it runs as at inference (no dropout) while heads train
        return self

    def distribution(self, obs: torch.Tensor, horizon: int | None = None) -> Normal:
        """Raw obs `(B, obs_dim)` -> Gaussian over normalised chunks `(B, k, A)` for the first
        `k = horizon` actions (default all `h`): RL that executes only `k` actions scores
        only those."""
        mean = self.policy.mean(obs)
        return self.gaussian.distribution(mean[:, : horizon or self.chunk_size])

    def log_prob(
        self, obs: torch.Tensor, chunk_norm: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`chunk_norm` `(B, k, A)` -> `(B,)`, summed over all `k * A` dimensions (`mask`
        `(B, k)` drops padded steps)."""
        return self.gaussian.log_prob(self.distribution(obs, chunk_norm.shape[1]), chunk_norm, mask)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw obs `(B, obs_dim)` -> `V(o)` `(B,)`."""
        task = obs[:, -len(self.config.tasks) :] if self.value_task_heads else None
        return self.value_head(self.policy.encode_obs(obs), task)

    @torch.no_grad()
    def predict(self, obs: np.ndarray | torch.Tensor, deterministic: bool = True) -> np.ndarray:
        """Env-space chunks `(B, h, A)`: the policy's own, or (`deterministic=False`) a
        sample from the Gaussian around it."""
        if deterministic:
            return self.policy.predict(obs)
        obs_t = self.policy.obs_tensor(obs)
        chunk = self.gaussian.distribution(self.policy.mean(obs_t)).sample()
        return self.normalizer.unnormalize_actions(chunk).numpy()

    def actor_parameters(self) -> list[nn.Parameter]:
        """What the policy loss trains: the log-std, and the family unless frozen."""
        frozen = self.trainable == "heads"
        return list(self.gaussian.parameters()) + ([] if frozen else list(self.policy.parameters()))

    def critic_parameters(self) -> list[nn.Parameter]:
        return list(self.value_head.parameters())

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The family's own BC loss (see `ChunkPolicy.loss`)."""
        return self.policy.loss(batch)
