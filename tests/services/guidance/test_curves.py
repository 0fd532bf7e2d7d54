"""The seeded curve generator keeps its promises: tank, turning radius, clearance, length."""

import math

import numpy as np
import pytest

from koi.services.guidance.bezier import curvature, evaluate
from koi.services.guidance.curves import (TANK, CurveError, CurveSpec, acceptable, episode_curve, random_curve,
                                         start_near)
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


def _one_attempt_at_a_time(rng, degree, spec=CurveSpec(), tank=TANK):
    """The generator as first written: draw an attempt with scalar uniform calls, check it, repeat."""
    lo = np.array([spec.margin, spec.margin])
    hi = np.array(tank) - spec.margin
    for _ in range(spec.attempts):
        pts = [rng.uniform(lo, hi)]
        heading = rng.uniform(-math.pi, math.pi)
        step = rng.uniform(*spec.polygon) / degree
        turn = spec.turn / math.sqrt(degree)
        for _ in range(degree):
            heading += rng.uniform(-turn, turn)
            pts.append(pts[-1] + step * np.array([math.cos(heading), math.sin(heading)]))
        P = np.array(pts)
        if np.all(P >= lo) and np.all(P <= hi) and acceptable(P, spec):
            return P
    return None


@pytest.mark.parametrize("spec, tank", [(CurveSpec(), TANK), (CurveSpec(margin=0.35, attempts=1500), TANK),
                                        (CurveSpec(min_radius=0.4, clearance=0.5), (4.0, 3.0))])
def test_the_block_screened_generator_gives_the_one_attempt_at_a_time_curves(spec, tank):
    """random_curve draws and screens attempts a block at a time: the curves are bit for bit those
    of drawing and checking one attempt after another, and the generator ends in the same state
    (the draws that follow, a start pose or the next curve, are the same too); a budget that runs
    out (1500 attempts: not a whole number of blocks; 21 of the 56 draws there) runs out alike."""
    for seed in range(4):
        for degree in (1, 2, 3, 6, 8, 10, 12):
            fast, slow = np.random.default_rng([seed, degree]), np.random.default_rng([seed, degree])
            for _ in range(2):
                try:
                    P = random_curve(fast, degree, spec, tank)
                except CurveError:
                    P = None
                ref = _one_attempt_at_a_time(slow, degree, spec, tank)
                assert (P is None) == (ref is None), (seed, degree)
                if P is not None:
                    assert np.array_equal(P, ref), (seed, degree)
                assert fast.bit_generator.state == slow.bit_generator.state, (seed, degree)
