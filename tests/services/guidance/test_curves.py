"""The seeded curve generator keeps its promises: tank, turning radius, clearance, length."""

import numpy as np
import pytest

from koi.services.guidance.bezier import curvature, evaluate
from koi.services.guidance.curves import TANK, CurveSpec, episode_curve, random_curve, start_near
from koi.services.guidance.path import arc_length_table
from koi.services.guidance.follower import Follower


@pytest.mark.parametrize("degree", [6, 8, 10])
def test_curves_meet_the_constraints(degree):
    spec = CurveSpec()
    rng = np.random.default_rng(degree)
    for _ in range(5):
        P = random_curve(rng, degree, spec)
        assert P.shape == (degree + 1, 2)
        w = np.linspace(0, 1, 5001)
        (B,) = evaluate(P, w)
        assert np.all(B >= spec.margin - 1e-9) and np.all(B <= np.array(TANK) - spec.margin + 1e-9)
        assert np.max(np.abs(curvature(P, w))) <= 1 / spec.min_radius + 1e-9
        _, s = arc_length_table(P, 5001)
        assert s[-1] >= spec.min_length
        far = np.abs(s[:, None] - s[None, :])[::10, ::10] > spec.clearance_arc
        dist = np.hypot(*(B[::10, None, :] - B[None, ::10, :]).transpose(2, 0, 1))
        assert np.min(dist[far]) >= spec.clearance - 0.01  # checked on 5 cm samples


def test_same_seed_same_curve_and_start():
    a, sa = episode_curve("paper", 3, 1)
    b, sb = episode_curve("paper", 3, 1)
    np.testing.assert_array_equal(a, b)
    assert sa == sb
    assert a.shape[0] == 11  # paper: degrees 6, 10, 8
    c, _ = episode_curve("paper", 4, 1)
    assert not np.array_equal(a, c)


def test_start_is_on_the_right_near_the_start():
    rng = np.random.default_rng(0)
    P = random_curve(rng, 6)
    for _ in range(20):
        x, y, yaw = start_near(rng, P)
        o = Follower(P).observe(0, 0, x, y, yaw)
        assert 0.02 <= o.d <= 0.15 + 1e-9
        assert abs(o.alpha) <= np.pi / 8 + 1e-9


def test_unknown_kind_and_impossible_spec():
    with pytest.raises(ValueError, match="unknown curve kind"):
        episode_curve("spiral", 0, 0)
    from koi.services.guidance.curves import CurveError

    with pytest.raises(CurveError):
        random_curve(np.random.default_rng(0), 6, CurveSpec(min_length=50.0, attempts=20))
