"""Chunk-level GAE (SPEC §2.1). Action level is the same with k = 1.

For transition t of one env, where the chunk ran `k_t` steps (k_t < h only when the episode
ended inside the chunk):

    delta_t = R_t + gamma^{k_t} * V(s_{t+k_t}) * (1 - terminated_t) - V(s_t)
    A_t     = delta_t + (gamma^{k_t} * lambda) * (1 - done_t) * A_{t+1}

`R_t = sum_{i<k_t} gamma^i r_{t+i}`. On truncation (time limit) V(s_{t+k_t}) is the value of
the observation where the chunk ended — we bootstrap; on termination we do not.
`done_t = terminated_t or truncated_t` cuts the recursion at episode ends.
"""

from __future__ import annotations

import torch


def chunk_gae(
    reward_sum: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    steps: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """All inputs `(T, N)` (time, env). `next_values[t]` is V at the obs where chunk t ended.

    The last row bootstraps from `next_values` (the rollout's end is not an episode end).
    Returns `(advantages, returns)` with `returns = advantages + values`.
    """
    T = reward_sum.shape[0]
    discount = gamma ** steps.to(values.dtype)
    not_term = 1.0 - terminated.to(values.dtype)
    not_done = 1.0 - (terminated | truncated).to(values.dtype)
    delta = reward_sum + discount * next_values * not_term - values
    adv = torch.zeros_like(values)
    last = torch.zeros_like(values[0])
    for t in reversed(range(T)):
        last = delta[t] + discount[t] * lam * not_done[t] * last
        adv[t] = last
    return adv, adv + values


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 − Var(returns − values) / Var(returns): 1 for a perfect critic, 0 for one that only
    knows the mean, negative when worse than that; NaN when the returns do not vary."""
    var = returns.var()
    if var == 0:
        return float("nan")
    return float(1 - (returns - values).var() / var)


def rollout_batch(ac, rollout, gamma: float, lam: float) -> dict[str, torch.Tensor]:
    """Chunk GAE over a `Rollout` (algos/rollout.py); the flat batch `ppo_update` takes."""
    T, N = rollout.rewards.shape
    with torch.no_grad():
        next_val = ac.value(rollout.final_obs.flatten(0, 1)).view(T, N)
    adv, ret = chunk_gae(
        rollout.rewards,
        rollout.values,
        next_val,
        rollout.steps,
        rollout.terminated,
        rollout.truncated,
        gamma,
        lam,
    )
    obs = rollout.obs.flatten(0, 1)
    batch = {
        "obs": obs,
        "chunks": rollout.chunks.flatten(0, 1),
        "logp": rollout.logp.flatten(),
        "values": rollout.values.flatten(),
        "adv": adv.flatten(),
        "ret": ret.flatten(),
    }
    cache = ac.frozen_output(obs)  # a frozen family runs once per rollout, not per epoch
    if cache is not None:
        batch["cache"] = cache
    return batch
