"""Observation/action normalisation that lives inside the policy (saved with its weights)."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """z-scores observations and actions with statistics fitted on a dataset.

    Stored as buffers, so a checkpoint carries them and a loaded policy needs no other file.
    Dimensions that never vary (e.g. a one-hot in a single-task dataset) get std 1.
    """

    def __init__(self, obs_dim: int, action_dim: int, min_std: float = 1e-2):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("act_mean", torch.zeros(action_dim))
        self.register_buffer("act_std", torch.ones(action_dim))

    @torch.no_grad()
    def fit(self, obs: torch.Tensor, actions: torch.Tensor) -> Normalizer:
        """`obs` `(N, obs_dim)`, `actions` `(M, action_dim)`."""
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(_safe_std(obs, self.min_std))
        self.act_mean.copy_(actions.mean(0))
        self.act_std.copy_(_safe_std(actions, self.min_std))
        return self

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.act_mean) / self.act_std

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.act_std + self.act_mean


def _safe_std(x: torch.Tensor, min_std: float) -> torch.Tensor:
    std = x.std(0, unbiased=False)
    return torch.where(std < min_std, torch.ones_like(std), std)
