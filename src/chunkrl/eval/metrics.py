"""Evaluation metrics (SPEC §4): success with bootstrap CI, return, and the trajectory-length
statistics of seed 000 — computed over successful episodes only."""

from __future__ import annotations

import math

import numpy as np


def bootstrap_ci(values, n_boot: int = 10_000, level: float = 0.95, seed: int = 0):
    """Percentile bootstrap CI of the mean. Returns `(low, high)`; `(nan, nan)` if empty."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), (n_boot, len(x)))].mean(1)
    alpha = (1 - level) / 2
    return (float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha)))


def success_ci(successes: int, episodes: int, level: float = 0.95) -> tuple[float, float]:
    """The percentile bootstrap CI of a success rate from its counts alone, exactly.

    Resampling n episodes of which k succeeded gives Binomial(n, k/n) successes, so the
    bootstrap's quantiles are that distribution's: no sampling noise, and a stored count is
    enough to reproduce the interval (no per-episode file needed)."""
    if episodes <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= episodes:
        raise ValueError(f"successes={successes} is not within 0..episodes={episodes}")
    p, n = successes / episodes, episodes
    j = np.arange(n + 1)
    if p in (0.0, 1.0):
        return (p, p)
    log_pmf = (
        np.array([math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in j])
        + j * math.log(p)
        + (n - j) * math.log1p(-p)
    )
    cdf = np.cumsum(np.exp(log_pmf))
    alpha = (1 - level) / 2
    lo = int(np.searchsorted(cdf, alpha))
    hi = int(np.searchsorted(cdf, 1 - alpha))
    return (lo / n, min(hi, n) / n)


def pooled_success_ci(rates, episodes) -> tuple[float, float]:
    """`success_ci` over several runs' episodes pooled, from each run's stored success rate
    and episode count (a results file holds no per-episode rows)."""
    wins = sum(round(r * n) for r, n in zip(rates, episodes))
    return success_ci(wins, sum(episodes))


def shortest_fraction_mean(lengths, fraction: float = 0.1) -> float:
    """Mean of the shortest `fraction` of lengths (at least one)."""
    x = np.sort(np.asarray(lengths, dtype=np.float64))
    if len(x) == 0:
        return math.nan
    k = max(1, math.ceil(fraction * len(x)))
    return float(x[:k].mean())


def summarize(
    successes,
    returns,
    lengths,
    queries=None,
    seconds=None,
    stages=None,
    scores=None,
    evaluations=None,
    policy_seconds=None,
) -> dict:
    """Per-group metrics. `lengths` are episode lengths (steps to success for successes);
    `stages` each episode's highest reward stage (staged suites: the mean, and the rate of
    reaching stage 4, which is gym-aloha's own success); `scores` each episode's score
    (Push-T's max coverage ratio) -> mean with a bootstrap CI; `evaluations` and
    `policy_seconds` each episode's network evaluations and policy time -> per control
    step."""
    s = np.asarray(successes, bool)
    lengths = np.asarray(lengths, dtype=np.float64)
    ok = lengths[s]
    lo, hi = success_ci(int(s.sum()), len(s))  # the bootstrap's, exactly: as BENCHMARKS'
    out = {
        "episodes": int(len(s)),
        "success": float(s.mean()) if len(s) else math.nan,
        "success_ci95": [lo, hi],
        "return": float(np.mean(returns)) if len(s) else math.nan,
        "length_success": float(ok.mean()) if len(ok) else math.nan,
        "length_p10": float(np.percentile(ok, 10)) if len(ok) else math.nan,
        "length_shortest10_mean": shortest_fraction_mean(ok),
    }
    if queries is not None:
        out["queries_per_episode"] = float(np.mean(queries))
    if stages is not None and len(stages) and max(stages) > 0:
        st = np.asarray(stages, dtype=np.float64)
        out["max_stage"] = float(st.mean())
        out["stage4"] = float((st >= 4).mean())
    steps = float(lengths.sum())
    if seconds is not None and steps > 0:
        out["ms_per_step"] = 1000.0 * float(np.sum(seconds)) / steps
    if scores is not None and len(scores):
        out["score"] = float(np.mean(scores))
        out["score_ci95"] = list(bootstrap_ci(scores))
    if evaluations is not None and steps > 0 and np.sum(evaluations) > 0:
        out["evaluations_per_step"] = float(np.sum(evaluations)) / steps
    if policy_seconds is not None and steps > 0:
        out["policy_ms_per_step"] = 1000.0 * float(np.sum(policy_seconds)) / steps
    return out
