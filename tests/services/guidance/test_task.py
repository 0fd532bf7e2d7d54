"""Reward, termination and the indexing rules at their boundaries (NOTES.md)."""

import math

import numpy as np
import pytest

from koi.services.guidance import metrics, task
from koi.services.guidance.task import END_OF_PATH, NOT_DONE, OFF_PATH, R_B, TIME_LIMIT
from koi.services.guidance.bezier import evaluate
from koi.services.guidance.follower import Follower

LINE = np.array([[0.0, 1.0], [3.0, 1.0]])


def test_reward_eq_9_at_its_boundaries():
    d = np.array([0.0, 0.1, -0.3, R_B - 1e-9, R_B, -R_B, 2.0])
    np.testing.assert_allclose(task.reward(d), [1.0, 1 - 0.1 / R_B, 1 - 0.3 / R_B, 1e-9 / R_B, -1, -1, -1], atol=1e-12)


def test_termination_codes_and_their_order():
    d = np.array([0.0, 0.643, -0.7, 0.1, 0.1, 0.7])
    k = np.array([5, 5, 5, 100, 99, 100])
    at_end = np.array([True, False, False, False, False, True])
    np.testing.assert_array_equal(task.termination(d, k, at_end),
                                  [END_OF_PATH, OFF_PATH, OFF_PATH, TIME_LIMIT, NOT_DONE, OFF_PATH])
    assert task.termination(np.array([0.0]), np.array([3]), np.array([True]), end_counts=False)[0] == NOT_DONE


def test_indexing_v_and_reward_of_the_first_poses():
    """Obs 0 has v = 0 and reward 0; obs 1 has v = |p1 - p0| / h and the reward of pose 1."""
    tr = Follower(LINE)
    o0 = tr.observe(7, 0, 0.5, 0.8, 0.0)
    assert (o0.k, o0.t_a, o0.v, o0.reward, o0.done) == (0, 0, 0.0, 0.0, False)
    assert o0.d == pytest.approx(0.2)
    o1 = tr.observe(7, 1, 0.6, 0.85, 0.1)
    assert o1.t_a == 1
    assert o1.v == pytest.approx(np.hypot(0.1, 0.05) / 0.5)
    assert o1.reward == pytest.approx(1 - 0.15 / R_B)
    o2 = tr.observe(7, 3, 0.8, 0.85, 0.1)  # pose 2 lost: v over the two steps
    assert o2.v == pytest.approx(0.2 / 1.0)
    with pytest.raises(ValueError):
        tr.observe(7, 3, 0.8, 0.85, 0.1)
    again = tr.observe(8, 0, 1.0, 1.0, 0.0)  # a new run restarts the measurement
    assert again.v == 0.0 and again.reward == 0.0


def test_off_path_and_end_and_time_limit_through_the_follower():
    tr = Follower(LINE, k_max=10)
    assert tr.observe(1, 0, 0.5, 1.0, 0.0).reason is None
    off = tr.observe(1, 1, 0.6, 1.0 - 0.643, 0.0)
    assert (off.done, off.reason, off.reward) == (True, "off_path", -1.0)
    tr.observe(2, 0, 2.5, 1.0, 0.0)
    end = tr.observe(2, 1, 3.05, 1.01, 0.0)
    assert (end.done, end.reason, end.at_end) == (True, "end_of_path", True)
    tr.observe(3, 0, 0.5, 1.0, 0.0)
    assert tr.observe(3, 9, 0.6, 1.0, 0.0).reason is None
    assert tr.observe(3, 10, 0.7, 1.0, 0.0).reason == "time_limit"


def test_s_left_is_the_arc_length_still_ahead_of_P():
    """s_left: the path's length less P's arc length, to within ds / 2 (P's nearest sample); 0 at
    the end point and past it; inf on open water (the end does not count); the same for one fish on
    floats as for a batch, and for torch."""
    import torch

    from koi.services.guidance import path

    tr = Follower(LINE)
    s = [tr.observe(1, k, x, 1.1, 0.0).s_left for k, x in enumerate([-0.2, 0.0, 0.754, 1.5, 2.996, 3.2])]
    np.testing.assert_allclose(s, [3.0, 3.0, 3.0 - 0.754, 1.5, 0.004, 0.0], atol=0.005 + 1e-12)
    assert s[-1] == 0.0 and type(s[0]) is float
    assert math.isinf(Follower(LINE, end_counts=False).observe(1, 0, 1.0, 1.0, 0.0).s_left)
    curve = np.array([[0.0, 0.0], [1.0, 1.5], [2.0, -1.0], [3.0, 0.5]])
    table = path.build([curve])
    pts, tangent = evaluate(curve, np.linspace(0, 1, 20001), 1)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    j = np.arange(0, 20001, 997)
    normal = np.stack([tangent[j, 1], -tangent[j, 0]], axis=1) / np.hypot(*tangent[j].T)[:, None]
    x, y = (pts[j] + 0.05 * normal).T  # 0.05 m to the right: P is the curve's point
    n = len(j)
    o = task.observe(table, x, y, np.zeros(n), np.zeros(n, dtype=np.int64), x, y, np.zeros(n, dtype=np.int64))
    np.testing.assert_allclose(o.s_left, table.length[0] - arc[j], atol=0.005 + 1e-6)
    assert np.all(np.diff(o.s_left) <= 0)
    t = task.observe(table.to(torch), torch.tensor(x), torch.tensor(y), torch.zeros(n), torch.zeros(n, dtype=torch.int64),
                     torch.tensor(x), torch.tensor(y), torch.zeros(n, dtype=torch.int64))
    np.testing.assert_allclose(t.s_left.numpy(), o.s_left, rtol=0, atol=1e-12)
    open_water = task.observe(table, x, y, np.zeros(n), np.zeros(n, dtype=np.int64), x, y, np.zeros(n, dtype=np.int64),
                              end_counts=False)
    assert np.all(np.isinf(open_water.s_left))


def test_metrics_of_table_2():
    d = [0.05, -0.12, 0.2, 0.0, -0.1]
    assert metrics.e_bar(d) == pytest.approx(0.094)
    assert metrics.e_max(d) == pytest.approx(0.2)
    assert metrics.k_o(d) == 2  # |d| > 0.1 strictly
    assert metrics.summary(d) == {"e_bar": pytest.approx(0.094), "e_max": 0.2, "k_o": 2}


def test_a_pose_too_far_for_floats_gives_non_finite_numbers_not_an_exception():
    """The follower's float path raises on an overflow (Python floats do, numpy does not): such a
    pose takes the same code on size-1 arrays and gives inf / nan, which the codec then refuses."""
    f = Follower(np.array([[0.5, 0.5], [1.5, 1.2], [2.5, 0.6]]))
    f.observe(0, 0, 1.0, 0.8, 0.0)
    o = f.observe(0, 1, 1e308, -1e308, 0.0)
    assert not all(math.isfinite(v) for v in (o.v, o.d, o.alpha, o.beta, o.reward))
    assert isinstance(o.d, float) and isinstance(o.t_a, int)
