"""The interface every chunk policy implements.

A policy maps a batch of observations `(B, obs_dim)` to a chunk `(B, h, action_dim)`.
Internally it works in normalised action space; `predict` returns env actions. Families
(MLP, ACT, diffusion) subclass `ChunkPolicy` and implement `mean_chunk`; the Gaussian head
and value head make any of them an actor-critic for PPO.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import ClassVar

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from chunkrl.core.errors import ConfigError, EnvError
from chunkrl.data.normalizer import Normalizer
from chunkrl.policies.features import ObsFeatures
from chunkrl.policies.heads import GaussianChunkHead, ValueHead


@dataclass
class PolicyConfig:
    """Fields every family shares. `obs_dim`/`action_dim` are filled from the dataset."""

    obs_dim: int = 0
    action_dim: int = 0
    chunk_size: int = 4
    """h: actions per chunk."""
    init_log_std: float = -1.0
    """Initial log-std of the Gaussian head (normalised action units)."""
    value_hidden: tuple[int, ...] = (256, 256)
    obs_features: str = ""
    """Extra inputs computed from the raw observation (policies/features.py); "" = none."""
    task_heads: bool = False
    """One actor output layer per task, picked by the task one-hot the observation ends with
    (one entry per `tasks`); the hidden layers stay shared."""
    value_task_heads: bool = False
    """The same for the value head (each task's returns get their own output layer)."""
    env: str = ""
    """Env the policy was trained for (informational; checked at eval)."""
    tasks: tuple[str, ...] = field(default_factory=tuple)

    def validate(self) -> None:
        for name in ("obs_dim", "action_dim", "chunk_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"policy.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("task_heads", "value_task_heads"):
            if getattr(self, name) and not 0 < len(self.tasks) < self.obs_dim:
                raise ConfigError(
                    f"policy.{name} needs an observation ending with a one-hot over the tasks; "
                    f"got {len(self.tasks)} tasks for obs_dim {self.obs_dim}"
                )

    def to_dict(self) -> dict:
        return asdict(self)


class ChunkPolicy(nn.Module):
    family: ClassVar[str] = ""
    config_cls: ClassVar[type[PolicyConfig]] = PolicyConfig

    def __init__(self, config: PolicyConfig):
        super().__init__()
        config.validate()
        self.config = config
        self.normalizer = Normalizer(config.obs_dim, config.action_dim)
        self.features = ObsFeatures(config.obs_features, config.obs_dim)
        self.input_dim = config.obs_dim + self.features.dim
        """Width of what the networks see: the normalised observation plus its features."""
        self.num_tasks = len(config.tasks) if config.task_heads else 0
        """Actor task heads: how many (0: one output layer for all tasks)."""
        value_tasks = len(config.tasks) if config.value_task_heads else 0
        self.gaussian = GaussianChunkHead(config.chunk_size, config.action_dim, config.init_log_std)
        self.value_head = ValueHead(self.input_dim, config.value_hidden, value_tasks)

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

    def task_onehot(self, obs: torch.Tensor) -> torch.Tensor | None:
        """The raw task one-hot the observation ends with (None without task heads)."""
        n = len(self.config.tasks)
        heads = self.config.task_heads or self.config.value_task_heads
        return obs[:, -n:] if heads else None

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw obs `(B, obs_dim)` -> deterministic normalised chunk `(B, h, A)`."""
        return self.mean_chunk(self.encode_obs(obs), self.task_onehot(obs))

    # --- shared -------------------------------------------------------------------------
    def with_task_heads(self, actor: bool = False, value: bool = False) -> ChunkPolicy:
        """This policy with one output layer per task added to the actor and/or the value
        head. New actor heads start as copies of the shared output layer, so the policy acts
        exactly as before; a new value head is freshly initialised (from torch's global RNG;
        BC never trains it). Every other weight is copied."""
        add_actor = actor and not self.config.task_heads
        add_value = value and not self.config.value_task_heads
        if not (add_actor or add_value):
            return self
        cfg = replace(
            self.config,
            task_heads=self.config.task_heads or actor,
            value_task_heads=self.config.value_task_heads or value,
        )
        new = type(self)(cfg)
        old, state = self.state_dict(), new.state_dict()
        # what both have is copied (a shape mismatch fails loudly in load_state_dict); what
        # only the old one has is the output layer the new heads replace
        for key in old.keys() & state.keys():
            if not (add_value and key.startswith("value_head.")):
                state[key] = old[key]
        if add_actor:
            shared, heads = self.task_head_layers()
            state[f"{heads}.weight"] = (
                old[f"{shared}.weight"].T.expand_as(state[f"{heads}.weight"]).clone()
            )
            state[f"{heads}.bias"] = old[f"{shared}.bias"].expand_as(state[f"{heads}.bias"]).clone()
        new.load_state_dict(state)
        return new.train(self.training)

    def task_head_layers(self) -> tuple[str, str]:
        """State-dict prefixes of the actor's shared output `nn.Linear` and of the
        `TaskHeads` that replace it (families that support adding task heads name them)."""
        raise NotImplementedError(f"{self.family} policies cannot add task heads")

    def check_obs(self, obs: torch.Tensor) -> None:
        if obs.ndim != 2 or obs.shape[1] != self.config.obs_dim:
            raise EnvError(
                f"observation has shape {tuple(obs.shape)} but the policy expects "
                f"(B, {self.config.obs_dim}) — was it trained on another env?"
            )

    def distribution(self, obs: torch.Tensor, horizon: int | None = None) -> Normal:
        """Gaussian over normalised chunks, `(B, k, A)` for the first `k = horizon` actions
        (default all `h`): RL that executes only `k` actions scores only those."""
        mean = self.mean(obs)
        return self.gaussian.distribution(mean[:, : horizon or self.chunk_size])

    def log_prob(self, obs: torch.Tensor, chunk_norm: torch.Tensor, mask=None) -> torch.Tensor:
        """`chunk_norm` `(B, k, A)` -> `(B,)`, summed over all `k * A` dimensions."""
        return self.gaussian.log_prob(self.distribution(obs, chunk_norm.shape[1]), chunk_norm, mask)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_head(self.encode_obs(obs), self.task_onehot(obs))

    @torch.no_grad()
    def predict(self, obs: np.ndarray | torch.Tensor, deterministic: bool = True) -> np.ndarray:
        """Env-space chunks `(B, h, A)` for a batch of observations `(B, obs_dim)`."""
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        if obs_t.ndim == 1:
            obs_t = obs_t[None]
        self.check_obs(obs_t)
        mean = self.mean(obs_t)
        if not deterministic:
            mean = self.gaussian.distribution(mean).sample()
        return self.normalizer.unnormalize_actions(mean).numpy()
