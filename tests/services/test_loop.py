"""The in-process loops' contract with the policies they drive."""

import numpy as np
import pytest

from koi.services.guidance.curves import random_curve, start_near
from koi.services.loop import run_episodes_physics
from koi.services.sim.fishmodel import FishModel
from koi.services.sim.physics import PhysicsFish
from koi.services.sim.surrogate import SurrogateModel


class _Recorder:
    """A policy that notes what the physics loop hands it and swims straight on."""

    needs_pose = True
    sees_fish = True

    def __init__(self):
        self.calls = []

    def reset(self):
        pass

    def set_path(self, control_points):
        pass

    def see_pose(self, k, x, y, yaw):
        self.pose = (x, y)

    def see_fish(self, fish, i):
        x, y, _ = fish.pose()
        self.calls.append((isinstance(fish, PhysicsFish), i, float(x[i]), float(y[i])))

    def act(self, t_a, v, d, alpha, beta):
        assert self.calls and self.calls[-1][2:] == pytest.approx(self.pose, abs=1e-12)  # handed before act
        return 3


def test_physics_loop_hands_an_analysis_policy_its_own_fish_before_each_decision():
    P = random_curve(np.random.default_rng(3), 6)
    starts = [start_near(np.random.default_rng([3, r]), P) for r in range(2)]
    policies = [_Recorder(), _Recorder()]
    recs = run_episodes_physics(FishModel.default(), SurrogateModel.default(), list(zip([P, P], starts, policies)), None)
    for j, (pol, rec) in enumerate(zip(policies, recs)):
        assert len(pol.calls) == len(rec["steps"]) - 1  # one decision per step but the last pose
        assert all(is_fish and i == j for is_fish, i, _, _ in pol.calls)
