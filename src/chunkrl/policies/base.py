"""The interface every chunk policy implements.

A policy maps a batch of observations `(B, obs_dim)` to a chunk `(B, h, action_dim)`.
Internally it works in normalised action space; `predict` returns env actions. Families
(MLP, ACT, diffusion) subclass `ChunkPolicy`, implement `mean_chunk` and their own BC `loss`,
and register with `policies.checkpoint.register_family`. A family has no RL heads:
`ActorCritic` (policies/actor_critic.py) adds them to any of them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from chunkrl.core.errors import ConfigError, EnvError
from chunkrl.data.normalizer import Normalizer
from chunkrl.policies.features import ObsFeatures


@dataclass
class PolicyConfig:
    """Fields every family shares. `obs_dim`/`action_dim` are filled from the dataset."""

    obs_dim: int = 0
    action_dim: int = 0
    chunk_size: int = 4
    """h: actions per chunk."""
    obs_features: str = ""
    """Extra inputs computed from the raw observation (policies/features.py); "" = none."""
    obs_feature_spec: dict = field(default_factory=dict)
    """The suite's spec of `obs_features` (`Suite.obs_features[name]`), stored here so a
    checkpoint computes its features without the env code."""
    task_heads: bool = False
    """One actor output layer per task, picked by the task one-hot the observation ends with
    (one entry per `tasks`); the hidden layers stay shared."""
    obs_frames: int = 1
    """Consecutive observations the env stacks into one (oldest first; `make_env(...,
    obs_frames=n)`): `obs_dim` is their total width. 1: the observation alone."""
    env: str = ""
    """Env the policy was trained for (informational: evaluation checks the observation
    size, and names this env when it does not match)."""
    tasks: tuple[str, ...] = field(default_factory=tuple)

    def validate(self) -> None:
        for name in ("obs_dim", "action_dim", "chunk_size", "obs_frames"):
            if getattr(self, name) < 1:
                raise ConfigError(f"policy.{name} must be >= 1, got {getattr(self, name)}")
        if self.task_heads and not 0 < len(self.tasks) < self.obs_dim:
            raise ConfigError(
                "policy.task_heads needs an observation ending with a one-hot over the tasks; "
                f"got {len(self.tasks)} tasks for obs_dim {self.obs_dim}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


def masked_step_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mean of `err` `(B, h, A)` over the chunk steps `mask` `(B, h)` keeps (padding past
    an episode's end drops out) and their action dimensions: every family's loss reduction."""
    m = mask.unsqueeze(-1).float()
    return (err * m).sum() / (m.sum() * err.shape[-1])


class ChunkPolicy(nn.Module):
    """A family subclasses this: sets `family` and `config_cls`, implements `mean_chunk` and
    `loss`, and is decorated with `register_family` so its checkpoints load by name."""

    family: ClassVar[str] = ""
    config_cls: ClassVar[type[PolicyConfig]] = PolicyConfig

    def __init__(self, config: PolicyConfig):
        super().__init__()
        config.validate()
        self.config = config
        self.normalizer = Normalizer(config.obs_dim, config.action_dim)
        self.features = ObsFeatures(config.obs_features, config.obs_feature_spec, config.obs_dim)
        self.input_dim = config.obs_dim + self.features.dim
        """Width of what the networks see: the normalised observation plus its features."""
        self.num_tasks = len(config.tasks) if config.task_heads else 0
        """Actor task heads: how many (0: one output layer for all tasks)."""
        self.evaluations = 0
        """Network evaluations `predict` has spent (one a row: compute accounting; a diffusion
        policy counts each denoising pass)."""

    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    # --- families implement this -------------------------------------------------------
    def mean_chunk(self, obs_in: torch.Tensor, task: torch.Tensor | None = None) -> torch.Tensor:
        """Encoded obs `(B, input_dim)` (see `encode_obs`) and, with task heads, the task
        one-hot `(B, num_tasks)` -> deterministic normalised chunk `(B, h, A)`."""
        raise NotImplementedError

    def encode_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw obs `(B, obs_dim)` -> the networks' input: normalised obs plus features."""
        return self.features(obs, self.normalizer.normalize_obs(obs))

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The family's BC loss, a scalar. `batch`: `obs` `(B, obs_dim)` raw, `actions`
        `(B, h, A)` in env units, `mask` `(B, h)` bool (False: padding past an episode's
        end)."""
        raise NotImplementedError

    def after_update(self) -> None:
        """Called by the trainer after each optimiser step (diffusion: the EMA weights)."""

    # --- shared -------------------------------------------------------------------------
    def task_onehot(self, obs: torch.Tensor) -> torch.Tensor | None:
        """The raw task one-hot the observation ends with (None without task heads)."""
        return obs[:, -len(self.config.tasks) :] if self.config.task_heads else None

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw obs `(B, obs_dim)` -> deterministic normalised chunk `(B, h, A)`."""
        return self.mean_chunk(self.encode_obs(obs), self.task_onehot(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """`policy(obs)`: raw observations `(B, obs_dim)` -> env-space chunks `(B, h, A)`,
        differentiable (`predict` is the checked, no-grad NumPy form evaluation uses). A
        diffusion policy samples here, without gradients, from its own generator."""
        return self.normalizer.unnormalize_actions(self.mean(obs))

    def check_obs(self, obs: torch.Tensor) -> None:
        if obs.ndim != 2 or obs.shape[1] != self.config.obs_dim:
            raise EnvError(
                f"observation has shape {tuple(obs.shape)} but the policy expects "
                f"(B, {self.config.obs_dim}) — was it trained on another env?"
            )

    def obs_tensor(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Observations `(B, obs_dim)` or one `(obs_dim,)` -> a checked float32 batch."""
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        if obs_t.ndim == 1:
            obs_t = obs_t[None]
        self.check_obs(obs_t)
        return obs_t

    @torch.no_grad()
    def predict(self, obs: np.ndarray | torch.Tensor, deterministic: bool = True) -> np.ndarray:
        """Env-space chunks `(B, h, A)` for a batch of observations `(B, obs_dim)`.
        `deterministic` is there for the interface `evaluate` calls (shared with
        `ActorCritic`, which can sample); a policy alone has no noise to sample."""
        if not deterministic:
            raise ConfigError(
                f"a {self.family} policy alone cannot sample; wrap it in ActorCritic for "
                "deterministic=False"
            )
        obs_t = self.obs_tensor(obs)
        self.evaluations += len(obs_t)
        return self.normalizer.unnormalize_actions(self.mean(obs_t)).numpy()
