"""Bidirectional Decoding (BID, Liu et al. 2024): pick one of N sampled chunks a step.

Each step draws `n` chunks from the policy and `n` from a weaker one (an early checkpoint)
for every env, in the policy's normalised action units, then, as the reference code does:

1. **backward coherence**: with a plan from the previous step (the executor's queue), keep
   the half of each set closest to it — distance `sum_t w_t |c_t - p_t|` over the planned
   steps, `w_t ~ rho^t` normalised;
2. **forward contrast**: among the kept strong samples pick the one whose mean distance to
   its `k` nearest other strong samples minus its mean distance to its `k` nearest weak
   samples is lowest (`k` = half the kept samples): a chunk in a dense mode of the strong
   policy and away from the weak policy's.

Run it with the `replan` executor (closed loop that keeps the chosen chunk as the plan the
next step is coherent with). Its cost is `2n` sampled chunks a step: that is the point of
the comparison with self-guidance.
"""

from __future__ import annotations

import numpy as np
import torch

from chunkrl.core.errors import ConfigError

WEAK_SEED = 0  # a loaded diffusion policy's own generator seed


class BIDSource:
    """`chunk_source` for `evaluate`: `(obs, env_ids, executor) -> chunks (len(ids), h, A)`."""

    def __init__(self, policy, weak, samples: int = 15, rho: float = 0.9):
        if samples < 2:
            raise ConfigError(f"BID needs at least 2 samples, got {samples}")
        if weak.config.chunk_size != policy.config.chunk_size:
            raise ConfigError("BID: the weak policy must predict chunks of the same size")
        for name in ("obs_dim", "action_dim", "obs_frames"):
            if getattr(weak.config, name) != getattr(policy.config, name):
                raise ConfigError(
                    f"BID: the weak policy's {name} {getattr(weak.config, name)} differs from "
                    f"the policy's {getattr(policy.config, name)} (--bid-weak is another "
                    "checkpoint of the same run)"
                )
        self.policy, self.weak, self.n, self.rho = policy, weak, int(samples), float(rho)

    @property
    def evaluations(self) -> int:
        """Network evaluations of both policies (what `evaluate` charges a BID step)."""
        return getattr(self.policy, "evaluations", 0) + getattr(self.weak, "evaluations", 0)

    def reseed(self, seed: int) -> None:
        """What `evaluate` calls with its seed base: the policy's noise from `seed`, the weak
        policy's from its start (seed 0, as a freshly loaded one), so each evaluation
        repeats."""
        for policy, value in ((self.policy, seed), (self.weak, WEAK_SEED)):
            if hasattr(policy, "reseed"):
                policy.reseed(value)

    def _samples(self, policy, obs: np.ndarray) -> torch.Tensor:
        """`n` chunks per observation `(B, n, h, A)`, both policies' in the policy's own
        normalised units (a weak checkpoint of another dataset normalises differently)."""
        rep = np.repeat(obs, self.n, axis=0)
        chunks = torch.as_tensor(policy.predict(rep))
        normalised = self.policy.normalizer.normalize_actions(chunks)
        return normalised.view(len(obs), self.n, *chunks.shape[1:])

    def __call__(self, obs: np.ndarray, env_ids: np.ndarray, executor) -> np.ndarray:
        strong = self._samples(self.policy, obs)
        weak = self._samples(self.weak, obs)
        if hasattr(executor, "planned"):
            plan, valid = executor.planned(env_ids)
            prior = self.policy.normalizer.normalize_actions(torch.as_tensor(plan))
            valid = torch.as_tensor(valid)
            strong = self.most_coherent(strong, prior, valid)
            weak = self.most_coherent(weak, prior, valid)
        best = strong[torch.arange(len(obs)), self.forward_contrast(strong, weak).argmin(1)]
        return self.policy.normalizer.unnormalize_actions(best).numpy()

    def most_coherent(self, samples, prior, valid) -> torch.Tensor:
        """The half of `samples` `(B, n, h, A)` closest to the previous plan `(B, h, A)`
        over its `valid` steps (an env without a plan keeps an arbitrary half: its samples
        are independent draws)."""
        h = samples.shape[2]
        t = torch.arange(h)
        w = (self.rho**t)[None] * (t[None] < valid[:, None])  # (B, h)
        w = w / w.sum(1, keepdim=True).clamp(min=1e-12)
        dist = (samples - prior[:, None]).norm(dim=-1)  # (B, n, h)
        cost = (dist * w[:, None]).sum(-1)
        keep = cost.argsort(1)[:, : max(2, samples.shape[1] // 2)]
        return samples[torch.arange(len(samples))[:, None], keep]

    @staticmethod
    def forward_contrast(strong, weak) -> torch.Tensor:
        """`(B, m)`: mean distance to the `k` nearest other strong samples minus to the `k`
        nearest weak samples, `k = max(1, m // 2)`."""
        flat_s, flat_w = strong.flatten(2), weak.flatten(2)
        m = strong.shape[1]
        k = max(1, m // 2)
        d_pos = torch.cdist(flat_s, flat_s).sort(-1).values[..., 1 : k + 1]  # skip itself
        d_neg = torch.cdist(flat_s, flat_w).sort(-1).values[..., :k]
        return d_pos.mean(-1) - d_neg.mean(-1)
