"""The LOS baseline steers toward the path and follows curves on the surrogate."""

import numpy as np
import pytest

from koi.services.guidance.curves import episode_curve
from koi.services.loop import run_episode
from koi.services.policy.los import LOSGains, LOSPolicy
from koi.services.sim.surrogate import SurrogateModel

MODEL = SurrogateModel.default()


def test_turns_toward_the_path():
    p = LOSPolicy()
    for ta in (0, 1):
        assert MODEL.A[p.act(ta, 0.3, 0.3, 0.0, 0.0), ta] > 0  # right of the path: turn left
        assert MODEL.A[p.act(ta, 0.3, -0.3, 0.0, 0.0), ta] < 0  # left of it: turn right
    on = p.act(0, 0.3, 0.0, 0.0, 0.0)
    assert abs(MODEL.A[on, 0]) == np.min(np.abs(MODEL.A[:, 0]))  # on the path, heading along it: least turn


def test_integral_state_resets():
    p = LOSPolicy(LOSGains(sigma=0.5))
    p.act(0, 0.3, 0.2, 0.0, 0.0)
    assert p.y_int != 0
    p.reset()
    assert p.y_int == 0


@pytest.mark.parametrize("kind", ["line", "bezier6", "bezier10"])
def test_follows_curves_on_the_surrogate(kind):
    for i in range(2):
        P, start = episode_curve(kind, 11, i)
        rec = run_episode(MODEL, P, start, LOSPolicy())
        assert rec["reached_end"], rec["reason"]
        assert rec["e_bar"] < 0.06
        steps = rec["steps"]
        assert [s["k"] for s in steps] == list(range(len(steps)))
        assert steps[-1]["m"] is None and all(s["m"] is not None for s in steps[:-1])
