"""Building blocks: an MLP trunk and per-task output layers (families use them), and the
RL heads `ActorCritic` adds to any family: a Gaussian exploration head over the whole chunk
and a value head."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.distributions import Normal

from chunkrl.core.errors import NonFiniteError


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int | None, act=nn.Mish) -> nn.Sequential:
    """Linear + activation per hidden width, then a linear output (`out_dim=None`: none, the
    trunk ends with the last activation)."""
    layers: list[nn.Module] = []
    d = in_dim
    for w in hidden:
        layers += [nn.Linear(d, w), act()]
        d = w
    if out_dim is not None:
        layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class TaskHeads(nn.Module):
    """One linear output layer per task, picked by the task one-hot:
    `(B, in_dim), (B, num_tasks) -> (B, out_dim)`. Initialised like `nn.Linear`, each head
    on its own (the multi-head output of multi-task RL: shared features, no task fighting
    another over the last layer's weights)."""

    def __init__(self, in_dim: int, out_dim: int, num_tasks: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(num_tasks, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_tasks, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, task_onehot: torch.Tensor) -> torch.Tensor:
        w = torch.einsum("bn,nio->bio", task_onehot, self.weight)
        return torch.einsum("bi,bio->bo", x, w) + task_onehot @ self.bias


# the log-std is clamped into this range; a parameter outside it gets no gradient
LOG_STD_RANGE = (-5.0, 1.0)


class GaussianChunkHead(nn.Module):
    """Diagonal Gaussian over the flattened `h * action_dim` chunk, state-independent log-std.

    The mean comes from the policy's deterministic output; the chunk's log-probability is
    the sum over all `h * action_dim` dimensions (one sample per chunk, as PPO needs).
    """

    def __init__(
        self,
        chunk_size: int,
        action_dim: int,
        init_log_std: float = -1.0,
    ):
        super().__init__()
        self.shape = (chunk_size, action_dim)
        self.log_std = nn.Parameter(torch.full((chunk_size, action_dim), float(init_log_std)))
        self.min_log_std, self.max_log_std = LOG_STD_RANGE

    @torch.no_grad()
    def keep_in_range(self) -> None:
        """After an optimiser step: AdamW's momentum can carry the log-std past the clamp,
        where it gets no gradient and would stay for the rest of the run."""
        self.log_std.clamp_(self.min_log_std, self.max_log_std)

    def distribution(self, mean: torch.Tensor) -> Normal:
        """`mean` `(B, k, A)`, `k <= h` -> Normal with the same shape."""
        log_std = self.log_std[: mean.shape[1]].clamp(self.min_log_std, self.max_log_std)
        # this check instead of torch's own validation (which would raise a ValueError deep in
        # torch.distributions), so a rollout pays for one check, not two
        if not (torch.isfinite(mean).all() and torch.isfinite(log_std).all()):
            raise NonFiniteError("policy output (chunk mean or log-std: weights or observations)")
        return Normal(mean, log_std.exp().expand_as(mean), validate_args=False)

    @staticmethod
    def log_prob(dist: Normal, chunk: torch.Tensor, mask: torch.Tensor | None = None):
        """Sum of per-dimension log-probs `(B,)`; `mask` `(B, h)` drops padded steps."""
        lp = dist.log_prob(chunk)
        if mask is not None:
            lp = lp * mask.unsqueeze(-1)
        return lp.flatten(1).sum(-1)

    @staticmethod
    def entropy(dist: Normal) -> torch.Tensor:
        return dist.entropy().flatten(1).sum(-1)

    @staticmethod
    def kl(p: Normal, q: Normal) -> torch.Tensor:
        """KL(p || q) for diagonal Gaussians, summed over the chunk, `(B,)`."""
        var_ratio = (p.scale / q.scale) ** 2
        t = ((p.loc - q.loc) / q.scale) ** 2
        return (0.5 * (var_ratio + t - 1 - var_ratio.log())).flatten(1).sum(-1)


class ValueHead(nn.Module):
    """`V(o)`: an MLP on the normalised observation, `(B, obs_dim) -> (B,)`; with
    `num_tasks > 0` its output layer is one per task (`TaskHeads`)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (256, 256), num_tasks: int = 0):
        super().__init__()
        self.net = mlp(obs_dim, hidden, None if num_tasks else 1, act=nn.Tanh)
        self.heads = TaskHeads(hidden[-1], 1, num_tasks) if num_tasks else None

    def forward(self, obs_norm: torch.Tensor, task_onehot: torch.Tensor | None = None):
        out = self.net(obs_norm)
        if self.heads is not None:
            out = self.heads(out, task_onehot)
        return out.squeeze(-1)
