"""One surrogate fish with its run state: the pure core the sim service wraps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import SurrogateModel, arc_pose, step_increments


@dataclass
class SurrogateFish:
    """A fish stepped by the surrogate. Pose (x, y) in m, yaw in rad (wrapped), k the step index
    of the current pose within run `run`, t simulated seconds since the reset."""

    model: SurrogateModel
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    k: int = 0
    run: int = -1

    @property
    def t(self) -> float:
        return self.k * self.model.h

    def reset(self, run: int, x: float, y: float, yaw: float) -> None:
        """Place the fish at rest at (x, y, yaw) and start run `run` at k = 0."""
        self.run, self.x, self.y, self.yaw, self.k = run, float(x), float(y), float(wrap_angle(np.float64(yaw))), 0

    def increments(self, m: int) -> tuple[float, float]:
        """Arc length (m) and heading change (rad) of the current step under action m."""
        s, dyaw = step_increments(np.array([self.k]), np.array([m]), self.model.D, self.model.A, self.model.ramp_base)
        return float(s[0]), float(dyaw[0])

    def pose_along(self, m: int, tau: float) -> tuple[float, float, float]:
        """The pose a fraction tau in [0, 1] through the current step under action m."""
        s, dyaw = self.increments(m)
        x, y, yaw = arc_pose(np.float64(self.x), np.float64(self.y), np.float64(self.yaw), s, dyaw, tau)
        return float(x), float(y), float(wrap_angle(yaw))

    def step(self, m: int) -> None:
        """Apply action m to step k: the fish moves to pose k+1."""
        self.x, self.y, self.yaw = self.pose_along(m, 1.0)
        self.k += 1
