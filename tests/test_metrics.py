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
