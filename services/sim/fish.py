"""One surrogate fish with its run state: the pure core the sim service wraps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koi.services.angles import wrap_angle
from koi.services.sim.effects import StepState, advance
from koi.services.sim.surrogate import SurrogateModel


@dataclass
class SurrogateFish:
    """A fish stepped by the surrogate and its effects (the model's `effects` block). Pose (x, y) in
    m, yaw in rad (wrapped), k the step index of the current pose within run `run`, t simulated
    seconds since the reset. `t_session` (s) is the session clock the battery fade reads: it
    advances h per step and keeps running across resets (the real-time sim sets it from its clock);
    m_prev and turn_prev (rad) are the previous step's action (-1: none yet) and turn."""

    model: SurrogateModel
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    k: int = 0
    run: int = -1
    t_session: float = 0.0
    m_prev: int = -1
    turn_prev: float = 0.0

    @property
    def t(self) -> float:
        return self.k * self.model.h

    def reset(self, run: int, x: float, y: float, yaw: float) -> None:
        """Place the fish at rest at (x, y, yaw) and start run `run` at k = 0."""
        self.run, self.x, self.y, self.yaw, self.k = run, float(x), float(y), float(wrap_angle(np.float64(yaw))), 0
        self.m_prev, self.turn_prev = -1, 0.0

    def _advance(self, m: int, tau: float):
        mod = self.model
        st = StepState(self.k, self.m_prev, float(self.turn_prev), float(self.t_session))
        try:  # plain floats: one fish
            out = advance(float(self.x), float(self.y), float(self.yaw), int(m), st, mod.D, mod.A, mod.ramp_base,
                          mod.h, mod.effects, float(tau))
        except (ArithmeticError, ValueError):  # a float overflow or domain error: size-1 arrays give inf / nan
            st = StepState(*(np.array([v]) for v in (st.k, st.m_prev, st.turn_prev, st.t_session)))
            with np.errstate(all="ignore"):
                out = advance(np.array([self.x]), np.array([self.y]), np.array([self.yaw]), np.array([m]), st, mod.D,
                              mod.A, mod.ramp_base, mod.h, mod.effects, tau)
            out = tuple(v[0] for v in out)
        return tuple(float(v) for v in out)

    def pose_along(self, m: int, tau: float) -> tuple[float, float, float]:
        """The pose a fraction tau in [0, 1] through the current step under action m."""
        x, y, yaw, _ = self._advance(m, tau)
        return x, y, float(wrap_angle(yaw))

    def step(self, m: int) -> None:
        """Apply action m to step k: the fish moves to pose k+1."""
        x, y, yaw, turn = self._advance(m, 1.0)
        self.x, self.y, self.yaw = x, y, float(wrap_angle(yaw))
        self.m_prev, self.turn_prev = int(m), turn
        self.t_session += self.model.h
        self.k += 1
