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
    if p in (0.0, 1.0):
        return (p, p)
    cdf = np.cumsum(_binomial_pmf(n, p))
    alpha = (1 - level) / 2
    lo = int(np.searchsorted(cdf, alpha))
    hi = int(np.searchsorted(cdf, 1 - alpha))
    return (lo / n, min(hi, n) / n)


def _binomial_pmf(n: int, p: float) -> np.ndarray:
    if p in (0.0, 1.0):
        return np.eye(n + 1)[int(p * n)]
    j = np.arange(n + 1)
    log_pmf = (
        np.array([math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in j])
        + j * math.log(p)
        + (n - j) * math.log1p(-p)
    )
    return np.exp(log_pmf)


def stratified_success_ci(successes, episodes, level: float = 0.95) -> tuple[float, float]:
    """The bootstrap CI of a mean over tasks of per-task success rates, each task's episodes
    resampled within the task (the task list is fixed: a resample never trades one task's
    episodes for another's). Exact where every task has as many episodes (the sum of the
    tasks' successes is then a convolution of binomials); else 100 000 seeded draws."""
    k, n = np.asarray(successes, np.int64), np.asarray(episodes, np.int64)
    if len(k) == 0 or (n <= 0).any():
        return (math.nan, math.nan)
    if ((k < 0) | (k > n)).any():
        raise ValueError(f"successes {k.tolist()} are not within 0..episodes {n.tolist()}")
    alpha = (1 - level) / 2
    if (n == n[0]).all():
        pmf = np.ones(1)
        for kt in k:
            pmf = np.convolve(pmf, _binomial_pmf(int(n[0]), kt / n[0]))
        cdf, total = np.cumsum(pmf), len(k) * int(n[0])
        lo, hi = int(np.searchsorted(cdf, alpha)), int(np.searchsorted(cdf, 1 - alpha))
        return (lo / total, min(hi, total) / total)
    draws = np.random.default_rng(0).binomial(n, k / n, (100_000, len(k))) / n
    means = draws.mean(1)
    return (float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha)))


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
    staged: bool | None = None,
) -> dict:
    """Per-group metrics. `lengths` are episode lengths (steps to success for successes);
    `stages` each episode's highest reward stage (staged suites: the mean, and the rate of
    reaching stage 4, which is gym-aloha's own success); `scores` each episode's score
    (Push-T's max coverage ratio) -> mean with a bootstrap CI; `evaluations` and
    `policy_seconds` each episode's network evaluations and policy time -> per control
    step. `staged`: whether the suite has stages (None: where any episode got past stage 0)."""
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
    if staged is None:
        staged = stages is not None and len(stages) > 0 and max(stages) > 0
    if staged and stages is not None and len(stages):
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
