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
from chunkrl.policies.heads import GaussianChunkHead, ValueHead, mlp

TRAINABLE = ("all", "heads", "action_head", "residual")


class ActorCritic(nn.Module):
    """`policy` plus a Gaussian head and a value head.

    `trainable`: "all" trains the family's weights and both heads; "heads" freezes the
    family (log-std and value head train; the chunk mean stays the policy's own);
    "action_head" also trains the family's output layer (a family that names one:
    `policy.action_head`, used as `policy.action_chunk(policy.head_features(obs_in))`,
    e.g. ACT); "residual" adds an MLP (widths `value_hidden`) on the encoded
    observation whose output (zero at the start) is added to the frozen family's chunk.
    With the family frozen its per-observation output is a constant of the update:
    `frozen_output(obs)` computes it once per rollout, `mean(obs, cache=...)` reuses it.
    `value_task_heads`: one value output layer per task, picked by the task one-hot the
    observation ends with (one entry per `policy.config.tasks`).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        init_log_std: float = -1.0,
        value_hidden: tuple[int, ...] = (256, 256),
        value_task_heads: bool = False,
        trainable: Literal["all", "heads", "action_head", "residual"] = "all",
    ):
        super().__init__()
        cfg = policy.config
        if trainable not in TRAINABLE:
            raise ConfigError(f"trainable must be one of {', '.join(TRAINABLE)}; got {trainable!r}")
        if hasattr(policy, "set_sampling"):  # its chunk is a sample, not a Gaussian's mean
            raise ConfigError(
                f"a {policy.family} policy samples its chunks by denoising: PPO around a "
                "Gaussian mean does not apply to it (diffusion-policy RL is not built)"
            )
        if trainable == "action_head" and not hasattr(policy, "action_chunk"):
            raise ConfigError(
                f"trainable='action_head': the {policy.family} family names no action head "
                "(act does)"
            )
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
        if trainable != "all":
            policy.requires_grad_(False)
        if trainable == "action_head":
            policy.action_head.requires_grad_(True)
        self.residual = None
        if trainable == "residual":  # after the policy: earlier modules' RNG draws unchanged
            out = cfg.chunk_size * cfg.action_dim
            self.residual = mlp(policy.input_dim, self.value_hidden, out)
            nn.init.zeros_(self.residual[-1].weight)
            nn.init.zeros_(self.residual[-1].bias)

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
        """Heads in `mode`; the family always as at inference (no dropout), trained or frozen:
        PPO's likelihood ratio compares the policy's log-probs at collection and at update, and
        two dropout masks made it noise from the first step (an ACT trained whole: clip fraction
        1.0 before any update)."""
        super().train(mode)
        self.policy.eval()
        return self

    def frozen_output(self, obs: torch.Tensor) -> torch.Tensor | None:
        """What the frozen family computes for raw obs `(B, obs_dim)` (None when it trains):
        its chunk `(B, h, A)`, or for "action_head" the features the head reads."""
        if self.trainable == "all":
            return None
        with torch.no_grad():
            obs_in = self.policy.encode_obs(obs)
            if self.trainable == "action_head":
                return self.policy.head_features(obs_in)
            return self.policy.mean_chunk(obs_in, self.policy.task_onehot(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """`ac(obs)`: raw observations -> the env-space mean chunk, residual or retrained
        head included (`ac.policy(obs)` would leave them out)."""
        return self.normalizer.unnormalize_actions(self.mean(obs))

    def mean(self, obs: torch.Tensor, cache: torch.Tensor | None = None) -> torch.Tensor:
        """The Gaussian's mean, a normalised chunk `(B, h, A)`; `cache` is
        `frozen_output(obs)` computed earlier (the frozen part is then not run again)."""
        if self.trainable == "all":
            return self.policy.mean(obs)
        cache = self.frozen_output(obs) if cache is None else cache
        if self.trainable == "action_head":
            return self.policy.action_chunk(cache)
        if self.residual is not None:
            delta = self.residual(self.policy.encode_obs(obs))
            return cache + delta.view_as(cache)
        return cache

    def distribution(
        self, obs: torch.Tensor, horizon: int | None = None, cache: torch.Tensor | None = None
    ) -> Normal:
        """Raw obs `(B, obs_dim)` -> Gaussian over normalised chunks `(B, k, A)` for the first
        `k = horizon` actions (default all `h`): RL that executes only `k` actions scores
        only those. `cache`: see `mean`."""
        mean = self.mean(obs, cache)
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

    @property
    def evaluations(self) -> int:
        """The wrapped policy's network evaluations (compute accounting)."""
        return self.policy.evaluations

    @torch.no_grad()
    def predict(self, obs: np.ndarray | torch.Tensor, deterministic: bool = True) -> np.ndarray:
        """Env-space chunks `(B, h, A)`: the policy's own, or (`deterministic=False`) a
        sample from the Gaussian around it."""
        obs_t = self.policy.obs_tensor(obs)
        self.policy.evaluations += len(obs_t)  # one network evaluation a row
        if deterministic:
            return self.normalizer.unnormalize_actions(self.mean(obs_t)).numpy()
        chunk = self.gaussian.distribution(self.mean(obs_t)).sample()
        return self.normalizer.unnormalize_actions(chunk).numpy()

    def actor_parameters(self) -> list[nn.Parameter]:
        """What the policy loss trains: the log-std, and what `trainable` unfreezes."""
        extra = {
            "all": self.policy,
            "heads": None,
            "action_head": getattr(self.policy, "action_head", None),
            "residual": self.residual,
        }[self.trainable]
        return list(self.gaussian.parameters()) + (
            [] if extra is None else list(extra.parameters())
        )

    def critic_parameters(self) -> list[nn.Parameter]:
        return list(self.value_head.parameters())

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The family's own BC loss (see `ChunkPolicy.loss`)."""
        return self.policy.loss(batch)
