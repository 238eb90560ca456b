"""Bidirectional Decoding (BID, Liu et al. 2024): pick one of N sampled chunks a step.

Each step draws `n` chunks from the policy and `n` from a weaker one (an early checkpoint)
for every env, in the policy's normalised action units, then, as the reference code does
(`bidirectional_sampler` of `YuejiangLIU/bid_diffusion`, with its Push-T script's settings
`nsample 15, nmode 3, decay 0.5`):

1. **backward coherence**: with a plan from the previous step (the executor's queue), keep
   the `n // modes` of each set closest to it — cost `sum_t w_t |c_t - p_t|` over the
   planned steps, `w_t ~ rho^t` normalised; without a plan (an episode's first step) every
   sample stays and the cost is 0;
2. **forward contrast**: a kept strong sample's mean distance to its `m // 2` nearest other
   strong samples minus its mean distance to its `m // 2` nearest weak samples (`m` kept),
   the distance between two chunks being the mean over their steps of `|c_t - c'_t|`;
3. the strong sample with the lowest backward cost plus forward contrast is the chunk: in
   a dense mode of the strong policy, away from the weak policy's, close to the plan.

One departure: the reference's negative distances come out as a (weak, strong) matrix
reduced over the strong samples, so strong sample i is charged weak sample i's distance to
the strong set, an unrelated sample's; here each strong sample is charged its own distance
to the weak set, as the paper describes.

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

    def __init__(self, policy, weak, samples: int = 15, rho: float = 0.5, modes: int = 3):
        if samples < 2:
            raise ConfigError(f"BID needs at least 2 samples, got {samples}")
        if not 1 <= modes <= samples // 2:
            raise ConfigError(f"BID modes must be in [1, samples // 2], got {modes}")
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
        self.modes = int(modes)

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
        best = torch.empty_like(strong[:, 0])
        valid = torch.zeros(len(obs), dtype=torch.long)
        if hasattr(executor, "planned"):
            plan, got = executor.planned(env_ids)
            prior = self.policy.normalizer.normalize_actions(torch.as_tensor(plan))
            valid = torch.as_tensor(got, dtype=torch.long)
        has_plan = valid > 0
        for planned in (True, False):  # apart: the kept sets differ in size
            rows = (has_plan == planned).nonzero().flatten()
            if len(rows):
                s, w, cost = strong[rows], weak[rows], torch.zeros(len(rows), self.n)
                if planned:
                    s, cost = self.most_coherent(s, prior[rows], valid[rows])
                    w, _ = self.most_coherent(w, prior[rows], valid[rows])
                pick = (cost + self.forward_contrast(s, w)).argmin(1)
                best[rows] = s[torch.arange(len(rows)), pick]
        return self.policy.normalizer.unnormalize_actions(best).numpy()

    def most_coherent(self, samples, prior, valid) -> tuple[torch.Tensor, torch.Tensor]:
        """The `n // modes` of `samples` `(B, n, h, A)` closest to the previous plan
        `(B, h, A)` over its `valid` steps, and their costs `(B, n // modes)`."""
        h = samples.shape[2]
        t = torch.arange(h)
        w = (self.rho**t)[None] * (t[None] < valid[:, None])  # (B, h)
        w = w / w.sum(1, keepdim=True).clamp(min=1e-12)
        dist = (samples - prior[:, None]).norm(dim=-1)  # (B, n, h)
        cost = (dist * w[:, None]).sum(-1)
        cost, keep = cost.sort(1)
        m = samples.shape[1] // self.modes
        rows = torch.arange(len(samples))[:, None]
        return samples[rows, keep[:, :m]], cost[:, :m]

    @staticmethod
    def forward_contrast(strong, weak) -> torch.Tensor:
        """`(B, m)`: mean distance to the `k` nearest other strong samples minus to the `k`
        nearest weak samples, `k = max(1, m // 2)`; a distance is the mean over the chunk's
        steps of the per-step distance."""
        m = strong.shape[1]
        k = max(1, m // 2)
        d_pos = _chunk_distances(strong, strong).sort(-1).values[..., 1 : k + 1]  # not itself
        d_neg = _chunk_distances(strong, weak).sort(-1).values[..., :k]
        return d_pos.mean(-1) - d_neg.mean(-1)


def _chunk_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`(B, m, n)`: the mean over steps of `|a_t - b_t|` for every pair of chunks of `a`
    `(B, m, h, A)` and `b` `(B, n, h, A)`."""
    return (a[:, :, None] - b[:, None]).norm(dim=-1).mean(-1)
