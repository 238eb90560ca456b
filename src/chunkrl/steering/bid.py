"""Bidirectional Decoding (BID, Liu et al. 2024): pick one of N sampled chunks a step.

Each step draws `n` chunks from the policy and `n` from a weaker one (an early checkpoint)
for every env, and keeps the chunk `c` with the lowest

    backward coherence  sum_t rho^t |c_t - p_t|^2   over the still-planned actions p of the
                        previous decision (the executor's queue), plus
    forward contrast    mean_{c' strong, != c} |c - c'|^2 - mean_{c' weak} |c - c'|^2,

in the policy's normalised action units. Run it with the `replan` executor (closed loop
that keeps the chosen chunk as the plan the next step is coherent with). Its cost is `2n`
sampled chunks a step: that is the point of the comparison with self-guidance.
"""

from __future__ import annotations

import numpy as np
import torch

from chunkrl.core.errors import ConfigError


class BIDSource:
    """`chunk_source` for `evaluate`: `(obs, env_ids, executor) -> chunks (len(ids), h, A)`."""

    def __init__(self, policy, weak, samples: int = 15, rho: float = 0.9):
        if samples < 2:
            raise ConfigError(f"BID needs at least 2 samples, got {samples}")
        if weak.config.chunk_size != policy.config.chunk_size:
            raise ConfigError("BID: the weak policy must predict chunks of the same size")
        self.policy, self.weak, self.n, self.rho = policy, weak, int(samples), float(rho)

    @property
    def evaluations(self) -> int:
        """Network evaluations of both policies (what `evaluate` charges a BID step)."""
        return getattr(self.policy, "evaluations", 0) + getattr(self.weak, "evaluations", 0)

    def _samples(self, policy, obs: np.ndarray) -> torch.Tensor:
        """`n` normalised chunks per observation: `(B, n, h, A)`."""
        rep = np.repeat(obs, self.n, axis=0)
        chunks = torch.as_tensor(policy.predict(rep))
        return policy.normalizer.normalize_actions(chunks).view(len(obs), self.n, *chunks.shape[1:])

    def __call__(self, obs: np.ndarray, env_ids: np.ndarray, executor) -> np.ndarray:
        strong = self._samples(self.policy, obs)
        weak = self._samples(self.weak, obs)
        cost = self.forward_contrast(strong, weak)
        if hasattr(executor, "planned"):
            plan, valid = executor.planned(env_ids)
            prior = self.policy.normalizer.normalize_actions(torch.as_tensor(plan))
            cost = cost + self.backward_coherence(strong, prior, torch.as_tensor(valid))
        best = strong[torch.arange(len(obs)), cost.argmin(1)]
        return self.policy.normalizer.unnormalize_actions(best).numpy()

    def backward_coherence(self, cand, prior, valid) -> torch.Tensor:
        """`(B, n)`: decayed squared distance to the previous plan over its valid steps."""
        h = cand.shape[2]
        t = torch.arange(h)
        w = (self.rho**t)[None] * (t[None] < valid[:, None])  # (B, h)
        d = ((cand - prior[:, None]) ** 2).sum(-1)  # (B, n, h)
        return (d * w[:, None]).sum(-1)

    @staticmethod
    def forward_contrast(strong, weak) -> torch.Tensor:
        """`(B, n)`: mean distance to the other strong samples minus to the weak ones."""
        flat_s, flat_w = strong.flatten(2), weak.flatten(2)
        d_pos = torch.cdist(flat_s, flat_s) ** 2  # the diagonal is 0
        d_neg = torch.cdist(flat_s, flat_w) ** 2
        n = strong.shape[1]
        return d_pos.sum(-1) / (n - 1) - d_neg.mean(-1)
