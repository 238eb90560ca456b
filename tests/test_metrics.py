import math

import numpy as np
import pytest

from chunkrl.eval import bootstrap_ci, shortest_fraction_mean, success_ci, summarize


def test_summarize_hand_computed():
    success = [1, 1, 0, 1]
    lengths = [10, 20, 500, 40]
    m = summarize(success, [1.0, 2.0, 3.0, 4.0], lengths)
    assert m["success"] == 0.75
    assert m["return"] == 2.5
    assert m["length_success"] == pytest.approx(70 / 3)
    # numpy linear percentile over [10, 20, 40]: 10 + 0.2 * (20 - 10)
    assert m["length_p10"] == pytest.approx(12.0)
    assert m["length_shortest10_mean"] == 10.0  # ceil(0.1 * 3) = 1 episode
    eight = summarize([1, 1, 1, 0, 0, 0, 0, 0], [0.0] * 8, [10] * 8)
    assert tuple(eight["success_ci95"]) == success_ci(3, 8) == (0.125, 0.75)  # the tables'


def test_shortest_fraction():
    assert shortest_fraction_mean(list(range(1, 21))) == 1.5  # 2 of 20
    assert math.isnan(shortest_fraction_mean([]))


def test_bootstrap_ci_brackets_mean():
    x = np.array([1] * 30 + [0] * 10, float)
    lo, hi = bootstrap_ci(x)
    assert lo < 0.75 < hi
    assert 0.55 < lo and hi < 0.9
    assert bootstrap_ci(np.ones(10)) == (1.0, 1.0)


def test_success_ci_is_the_bootstrap_of_the_counts_without_its_sampling_noise():
    # Binomial(50, 0.9): P(X <= 40) = 0.0245 < 0.025 <= P(X <= 41); P(X <= 48) = 0.966 < 0.975
    assert success_ci(45, 50) == (0.82, 0.98)
    x = np.random.default_rng(0).permutation([1.0] * 134 + [0.0] * 16)
    mc = bootstrap_ci(x, n_boot=40_000)
    assert np.allclose(success_ci(134, 150), mc, atol=1 / 150 + 1e-9)
    assert success_ci(0, 50) == (0.0, 0.0) and success_ci(50, 50) == (1.0, 1.0)
    assert all(math.isnan(v) for v in success_ci(0, 0))
    with pytest.raises(ValueError, match="successes=51"):
        success_ci(51, 50)


def test_no_successes():
    m = summarize([0, 0], [0, 0], [500, 500])
    assert m["success"] == 0 and math.isnan(m["length_success"])


def test_pooled_success_ci_is_the_interval_of_the_summed_counts():
    from chunkrl.eval.metrics import pooled_success_ci

    assert pooled_success_ci([0.58, 0.52, 0.72], [50, 50, 50]) == success_ci(91, 150)
    assert pooled_success_ci([0.5, 1.0], [10, 40]) == success_ci(45, 50)


def test_the_mean_rows_ci_resamples_each_task_within_the_task():
    """The mean row's success is the mean of per-task rates; its CI must be that mean's under
    resampling within each task: a task at 10 / 10 and one at 0 / 10 always average 0.5."""
    from chunkrl.eval import EpisodeResult, stratified_success_ci, summarize_results

    assert stratified_success_ci([10, 0], [10, 10]) == (0.5, 0.5)
    assert stratified_success_ci([45], [50]) == success_ci(45, 50)  # one task: the plain CI
    # exact (a convolution) against the bootstrap it stands for, 3 tasks at 0.9 / 0.1 / 0.5
    k, n = np.array([18, 2, 10]), 20
    rng = np.random.default_rng(1)
    mc = (rng.binomial(n, k / n, (200_000, 3)) / n).mean(1)
    lo, hi = stratified_success_ci(k, [n] * 3)
    assert abs(lo - np.quantile(mc, 0.025)) <= 1 / 60 + 1e-9
    assert abs(hi - np.quantile(mc, 0.975)) <= 1 / 60 + 1e-9
    assert hi - lo < np.subtract(*success_ci(30, 60)[::-1])  # narrower than pooling episodes
    uneven = stratified_success_ci([9, 1], [10, 20])  # seeded draws: the same every call
    assert uneven == stratified_success_ci([9, 1], [10, 20]) and uneven[0] < 0.475 < uneven[1]
    with pytest.raises(ValueError, match=r"successes \[11\] are not within 0..episodes \[10\]"):
        stratified_success_ci([11], [10])

    def episode(task, k, success):
        return EpisodeResult(task, k, success, 0.0, 10, 1, 0.1)

    results = [episode("a", k, True) for k in range(10)] + [
        episode("b", k, False) for k in range(10)
    ]
    mean = summarize_results(results)["mean"]
    assert mean["success"] == 0.5 and mean["success_ci95"] == [0.5, 0.5]


def test_a_staged_suite_reports_its_stages_when_no_episode_leaves_stage_0():
    from chunkrl.eval import EpisodeResult, summarize_results
    from chunkrl.eval.report import eval_point

    failed = [EpisodeResult("t", k, False, 0.0, 400, 20, 1.0, staged=True) for k in range(4)]
    assert summarize_results(failed)["mean"]["stage4"] == 0.0
    assert eval_point(failed, 100)["max_stage"] == 0.0
    unstaged = [EpisodeResult("t", k, False, 0.0, 500, 20, 1.0) for k in range(4)]
    assert "stage4" not in summarize_results(unstaged)["mean"]


def test_episode_seconds_share_the_evaluations_wall_clock_among_envs_side_by_side():
    """`ms_per_step` is wall-clock per env step: with 3 envs stepping side by side, the
    episodes' seconds must add up to the evaluation's wall-clock, not to 3 times it."""
    import time

    from chunkrl.eval import eval_venv, evaluate, summarize_results
    from chunkrl.experts import ScriptedPolicy

    expert = ScriptedPolicy("metaworld/mt10")
    venv = eval_venv(expert, "metaworld/mt10", ["reach-v3"], envs_per_task=3, num_workers=0)
    try:  # the envs built first: their construction is no evaluation's wall-clock
        t0 = time.perf_counter()
        results = evaluate(expert, "metaworld/mt10", 6, tasks=["reach-v3"], venv=venv)
        wall = time.perf_counter() - t0
    finally:
        venv.close()
    total = sum(r.seconds for r in results)
    assert 0.5 * wall < total <= wall
    steps = sum(r.length for r in results)
    assert summarize_results(results)["mean"]["ms_per_step"] == pytest.approx(1000 * total / steps)
