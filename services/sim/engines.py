"""The sim's fish engines behind one interface (`SurrogateFish` and `PhysicsSingleFish`).

Both have `reset(run, x, y, yaw)`, `step(m)`, `pose_along(m, tau)` (the pose a fraction tau of
the current step under action m), and the state `x, y` (m), `yaw` (rad, wrapped), `k`, `run`, `t`
(s). The sim service, the in-process loop and `koi eval` use them.
"""

from __future__ import annotations

import numpy as np

from services.sim.fish import SurrogateFish
from services.sim.fishmodel import FishModel
from services.sim.physics import PhysicsFish
from services.sim.surrogate import SurrogateModel, wrap_angle

ENGINES = ("surrogate", "physics")


class PhysicsSingleFish:
    """One physics fish stepped by actions m (the surrogate table's inputs X^m, rad).

    `pose_along(m, tau)` integrates from the step's start state, so a late action re-plans the
    step from its start (as the surrogate engine does); calls with the same m and growing tau
    continue from where the last stopped."""

    def __init__(self, model: FishModel, X):
        self.model = model
        self.X = np.asarray(X, dtype=np.float64)
        self.fish = PhysicsFish(1, model)
        self.h = model.cpg.h
        self.k, self.run = 0, -1
        self._start = self.fish.snapshot()
        self._m: int | None = None
        self._set_pose()

    def _set_pose(self) -> None:
        x, y, yaw = self.fish.pose()
        self.x, self.y, self.yaw = float(x[0]), float(y[0]), float(wrap_angle(yaw[0]))

    @property
    def t(self) -> float:
        return self.k * self.h

    def reset(self, run: int, x: float, y: float, yaw: float) -> None:
        self.run, self.k = run, 0
        self.fish.reset(x, y, yaw)
        self._start, self._m = self.fish.snapshot(), None
        self._set_pose()

    def pose_along(self, m: int, tau: float) -> tuple[float, float, float]:
        target = tau * self.h
        if self._m != m or self.fish.tau[0] > target + 1e-9:
            self.fish.restore(self._start)
            self._m = m
        self.fish.advance(np.array([self.X[m]]), target)
        x, y, yaw = self.fish.pose()
        return float(x[0]), float(y[0]), float(wrap_angle(yaw[0]))

    def step(self, m: int) -> None:
        self.pose_along(m, 1.0)
        self.fish.end_step(np.array([self.X[m]]))
        self._start, self._m = self.fish.snapshot(), None
        self.k += 1
        self._set_pose()


def make_fish(engine: str, table: SurrogateModel, fish_model: FishModel | None = None):
    """A fish of `engine`: the surrogate with `table`, or the physics fish (`fish_model`, the
    shipped default if None) driven by `table`'s inputs X^m."""
    if engine == "surrogate":
        return SurrogateFish(table)
    if engine == "physics":
        return PhysicsSingleFish(fish_model or FishModel.default(), table.X)
    raise ValueError(f"unknown engine {engine!r} (known: {', '.join(ENGINES)})")
