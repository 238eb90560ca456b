"""The PPO update (SB3's `train`), with auxiliary losses as objects.

    loss = beta_t * (L_clip - c_ent * H) + c_v * L_value + sum_j aux_j(minibatch)

`L_value` is CleanRL's `0.5 * mean((V - R)^2)` (SB3 leaves out the 0.5), so `c_v = 0.5` weighs
the squared error by 0.25.

`SelfBC` adds `c_bc * L_BC` on a minibatch of the demo buffer (`L_BC = -log pi(chunk | o)` per
action dimension), `KLAnchor` adds `beta_KL * KL(pi || pi_0)` to a frozen copy of the initial
policy, decayed each iteration. A new auxiliary loss is a new class with `loss(ac, obs, dist)`.
"""

from __future__ import annotations

import numpy as np
import torch

from chunkrl.algos.demo_buffer import DemoBuffer
from chunkrl.algos.training_state import clipped_step
from chunkrl.policies import GaussianChunkHead

MAX_LOG_RATIO = 20.0


def ppo_losses(
    ac, obs, chunks, old_logp, old_values, adv, returns, clip, value_clip, cache=None
) -> dict:
    """Clipped surrogate on whole-chunk likelihood ratios, (clipped) value loss, entropy.

    `chunks` `(B, k, A)` normalised; the ratio is `exp(sum of k*A log-prob differences)`;
    advantages are normalised per minibatch. `cache`: the frozen family's output
    (`ActorCritic.frozen_output`), computed once per rollout."""
    k = chunks.shape[1]
    dist = ac.distribution(obs, k, cache)
    log_ratio = GaussianChunkHead.log_prob(dist, chunks) - old_logp
    # A sharp Gaussian over k*A dims (ALOHA: 280) can move a chunk's log-ratio past 88 in a few
    # minibatches, where exp overflows and the step turns every weight into NaN. Past e^20 the
    # clip has long stopped the gradient of a positive advantage; the cap stops it for a
    # negative one too (the clamp passes no gradient) and keeps the loss finite.
    ratio = log_ratio.clamp(max=MAX_LOG_RATIO).exp()
    a = adv
    if len(adv) > 1:
        a = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean()
    v = ac.value(obs)
    v_loss = (v - returns) ** 2
    if value_clip is not None:
        v_clipped = old_values + (v - old_values).clamp(-value_clip, value_clip)
        v_loss = torch.max(v_loss, (v_clipped - returns) ** 2)
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean().item()
        clipfrac = ((ratio - 1).abs() > clip).float().mean().item()
    return {
        "dist": dist,
        "policy": pg_loss,
        "value": 0.5 * v_loss.mean(),
        "entropy": GaussianChunkHead.entropy(dist).mean(),
        "approx_kl": approx_kl,
        "clipfrac": clipfrac,
    }


def bc_nll(ac, obs, chunks, mask) -> torch.Tensor:
    """`L_BC = -log pi(chunk | o)` per action dimension (the sum's scale grows with k * A);
    `chunks` in env units, `mask` marks the steps that ran."""
    dist = ac.distribution(obs, chunks.shape[1])
    target = ac.normalizer.normalize_actions(chunks)
    n_dims = mask.sum(1) * chunks.shape[2]
    return -(GaussianChunkHead.log_prob(dist, target, mask) / n_dims).mean()


class SelfBC:
    """`coef * L_BC` on a fresh minibatch of the self-updating demo buffer."""

    name = "loss/bc"

    def __init__(self, buffer: DemoBuffer, coef: float, batch_size: int, gen: torch.Generator):
        self.buffer, self.coef, self.batch_size, self.gen = buffer, coef, batch_size, gen

    def loss(self, ac, obs, dist, **_) -> tuple[torch.Tensor, float] | None:
        bc = bc_nll(ac, *self.buffer.sample(self.batch_size, self.gen))
        return self.coef * bc, bc.item()

    def extra_steps(self, ac, opt, steps: int, max_grad_norm: float) -> dict[str, float]:
        """BC-only updates after the PPO epochs (fresh buffer minibatches); their mean loss,
        or the non-finite statistic that stopped them before a bad step."""
        losses = []
        for _ in range(steps):
            bc = bc_nll(ac, *self.buffer.sample(self.batch_size, self.gen))
            bad = clipped_step(ac, opt, self.coef * bc, max_grad_norm, "loss/bc_extra")
            if bad is not None:
                return dict([bad])
            losses.append(bc.item())
        return {"loss/bc_extra": float(np.mean(losses))}


class KLAnchor:
    """`beta_KL * KL(pi || pi_0)`, with `beta_KL = coef * decay ** iteration`; `prior` (the
    frozen initial policy) may be None when `coef` is 0."""

    name = "loss/kl_prior"

    def __init__(self, prior, coef: float, decay: float):
        self.prior, self.coef, self.decay, self.beta = prior, coef, decay, coef

    def set_iteration(self, iteration: int) -> None:
        self.beta = self.coef * self.decay**iteration

    def prior_means(self, obs: torch.Tensor) -> torch.Tensor:
        """The prior's chunk means for a rollout's observations (once per rollout)."""
        with torch.no_grad():
            return self.prior.mean(obs)

    def loss(self, ac, obs, dist, prior_mean=None) -> tuple[torch.Tensor, float] | None:
        if self.beta <= 0:
            return None
        with torch.no_grad():
            k = dist.loc.shape[1]
            if prior_mean is None:
                prior = self.prior.distribution(obs, k)
            else:
                prior = self.prior.gaussian.distribution(prior_mean[:, :k])
        kl = GaussianChunkHead.kl(dist, prior).mean()
        return self.beta * kl, kl.item()


def ppo_update(ac, opt, batch: dict, cfg, beta: float, aux: list, gen: torch.Generator) -> dict:
    """`cfg.epochs` epochs of minibatch PPO on the flat `batch` (obs, chunks, logp, values,
    adv, ret); returns the mean of each logged quantity."""
    n = len(batch["obs"])
    mb = min(cfg.minibatch_size, n)
    stats: dict[str, list[float]] = {}
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        for first in range(0, n - mb + 1, mb):
            idx = perm[first : first + mb]
            out = ppo_losses(
                ac,
                *(batch[key][idx] for key in ("obs", "chunks", "logp", "values", "adv", "ret")),
                cfg.clip,
                cfg.value_clip,
                batch["cache"][idx] if "cache" in batch else None,
            )
            loss = (
                beta * (out["policy"] - cfg.ent_coef * out["entropy"]) + cfg.vf_coef * out["value"]
            )
            for term in aux:
                extra = {"prior_mean": batch["prior_mean"][idx]} if "prior_mean" in batch else {}
                got = term.loss(ac, batch["obs"][idx], out["dist"], **extra)
                if got is not None:
                    loss = loss + got[0]
                    stats.setdefault(term.name, []).append(got[1])
            for name in ("approx_kl", "clipfrac"):
                stats.setdefault(f"ppo/{name}", []).append(out[name])
            # as SB3: a minibatch already past target_kl ends the update before its step
            if cfg.target_kl is not None and out["approx_kl"] > cfg.target_kl:
                stats["ppo/stopped_early"] = [1.0]
                return _means(stats)
            bad = clipped_step(ac, opt, loss, cfg.max_grad_norm)
            if bad is not None:  # the caller stops the run on it
                stats.setdefault(bad[0], []).append(bad[1])
                return _means(stats)
            for name in ("policy", "value", "entropy"):
                stats.setdefault(f"loss/{name}", []).append(out[name].item())
    return _means(stats)


def _means(stats: dict[str, list[float]]) -> dict[str, float]:
    return {name: float(np.mean(v)) for name, v in stats.items()}
