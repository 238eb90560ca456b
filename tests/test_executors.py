import numpy as np
import pytest

from chunkrl.core import ConfigError
from chunkrl.steering import ClosedLoop, OpenLoop, TemporalEnsemble, make_executor


def test_open_loop_runs_n_exec_then_queries():
    ex = OpenLoop(2, chunk_size=4, action_dim=1, n_exec=3)
    assert ex.needs_query().all()
    chunks = np.arange(8, dtype=np.float32).reshape(2, 4, 1)
    ex.update(np.array([0, 1]), chunks)
    plan, lengths = ex.plan()
    np.testing.assert_array_equal(lengths, [3, 3])
    np.testing.assert_array_equal(plan[1, :3, 0], [4, 5, 6])
    ex.advance(np.array([1, 3]))  # env 0 ran one step only (e.g. interrupted)
    np.testing.assert_array_equal(ex.needs_query(), [False, True])
    plan, lengths = ex.plan()
    assert lengths[0] == 2 and plan[0, 0, 0] == 1
    for bad in (0, 5, "2", 2.0, True):  # a checkpoint's record may hold any JSON value
        with pytest.raises(
            ConfigError, match=rf"n_exec must be an integer in \[1, 4\], got {bad!r}$"
        ):
            OpenLoop(1, chunk_size=4, action_dim=1, n_exec=bad)


def test_closed_loop_is_one_step():
    ex = ClosedLoop(1, 4, 2)
    ex.update(np.array([0]), np.ones((1, 4, 2)))
    assert ex.plan()[1][0] == 1


def test_temporal_ensemble_weights():
    m = 0.5
    ex = TemporalEnsemble(1, chunk_size=3, action_dim=1, m=m)
    ex.update(np.array([0]), np.array([[[0.0], [1.0], [2.0]]]))  # made at t=0
    plan, n = ex.plan()
    assert n[0] == 1 and plan[0, 0, 0] == 0.0
    ex.advance(np.array([1]))
    ex.update(np.array([0]), np.array([[[10.0], [11.0], [12.0]]]))  # made at t=1
    # predictions for t=1: old chunk says 1 (oldest, i=0, weight 1), new says 10 (weight e^-m)
    w0, w1 = 1.0, np.exp(-m)
    assert ex.plan()[0][0, 0, 0] == pytest.approx((w0 * 1 + w1 * 10) / (w0 + w1))
    ex.advance(np.array([1]))
    ex.update(np.array([0]), np.array([[[20.0], [21.0], [22.0]]]))  # t=2
    w = np.exp(-m * np.arange(3))
    assert ex.plan()[0][0, 0, 0] == pytest.approx((w @ [2, 11, 20]) / w.sum())
    ex.advance(np.array([1]))
    ex.update(np.array([0]), np.array([[[30.0], [31.0], [32.0]]]))  # t=3: first chunk expired
    w = np.exp(-m * np.arange(3))
    assert ex.plan()[0][0, 0, 0] == pytest.approx((w @ [12, 21, 30]) / w.sum())


def test_temporal_ensemble_of_equal_predictions_is_that_prediction_for_any_m():
    """The weights count from the oldest prediction held: with a short history and a large m
    they used to underflow (counted from slot h - 1) and pull the action towards 0."""
    for m in (0.01, 2.0, 10.0):
        ex = TemporalEnsemble(1, chunk_size=20, action_dim=1, m=m)
        for _ in range(8):
            ex.update(np.array([0]), np.ones((1, 20, 1)))
            assert ex.plan()[0][0, 0, 0] == pytest.approx(1.0)
            ex.advance(np.array([1]))


def test_temporal_ensemble_with_a_large_negative_m_stays_finite():
    """m < 0 weighs newer predictions more (LeRobot allows it); exp(-m i) overflowed to inf
    and the ensemble sent NaN actions to the simulator."""
    ex = TemporalEnsemble(2, chunk_size=20, action_dim=1, m=-200.0)
    with np.errstate(over="raise", invalid="raise"):  # not even env 1, which holds nothing
        for step in range(8):
            ex.update(np.array([0]), np.full((1, 20, 1), float(step)))
            plan = ex.plan()[0]
            assert plan[0, 0, 0] == pytest.approx(step)  # all weight on the newest
            assert np.isfinite(plan).all()
            ex.advance(np.array([1, 0]))


def test_make_executor_errors():
    with pytest.raises(ConfigError, match="unknown executor"):
        make_executor("nope", 1, 4, 2)
    with pytest.raises(ConfigError, match="n_exec"):
        OpenLoop(1, 4, 2, n_exec=5)
