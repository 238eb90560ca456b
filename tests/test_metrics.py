import math

import numpy as np
import pytest

from chunkrl.eval import bootstrap_ci, shortest_fraction_mean, summarize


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


def test_shortest_fraction():
    assert shortest_fraction_mean(list(range(1, 21))) == 1.5  # 2 of 20
    assert math.isnan(shortest_fraction_mean([]))


def test_bootstrap_ci_brackets_mean():
    x = np.array([1] * 30 + [0] * 10, float)
    lo, hi = bootstrap_ci(x)
    assert lo < 0.75 < hi
    assert 0.55 < lo and hi < 0.9
    assert bootstrap_ci(np.ones(10)) == (1.0, 1.0)


def test_no_successes():
    m = summarize([0, 0], [0, 0], [500, 500])
    assert m["success"] == 0 and math.isnan(m["length_success"])
