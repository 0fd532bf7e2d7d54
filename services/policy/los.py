"""The classical baseline: integral line-of-sight guidance (ILOS) mapped onto the 7 actions.

ILOS (Fossen's integral LOS, e.g. Fossen and Pettersen 2014; Lekkas and Fossen 2012) steers the
heading relative to the path tangent toward

    alpha_d = atan((d + sigma * y_int) / Delta),   y_int' = Delta d / (Delta^2 + (d + sigma y_int)^2)

(d > 0 on the right of the path, so alpha_d > 0 turns left, toward it). The heading error
e = wrap(alpha_d - alpha) asks for a turn of K * e over the coming step, and the action is the
one whose heading change A[m][t_a] in the surrogate table is closest to that turn: the table is
the controller's model of the actuator, so the two halves of a beat (t_a) are told apart.

The default gains come from the sweep in `koi.services.policy.los_sweep` (run it with
`python -m koi.services.policy.los_sweep`); its table is in that module's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import SurrogateModel


@dataclass(frozen=True)
class LOSGains:
    """Delta: look-ahead distance (m); K: fraction of the heading error turned per step (-);
    sigma: integral gain (-), 0 for plain LOS."""

    Delta: float = 0.1
    K: float = 1.5
    sigma: float = 0.0


class LOSPolicy:
    """ILOS on the 7 actions of a surrogate table (the paper's Table 1 by default)."""

    version = "1"

    def __init__(self, gains: LOSGains = LOSGains(), model: SurrogateModel | None = None):
        self.gains = gains
        self.model = model or SurrogateModel.default()
        self.name = f"los/{self.version}"
        self.y_int = 0.0
        self._turns = [self.model.A[:, t_a].tolist() for t_a in (0, 1)]  # A[m][t_a] as floats, by t_a

    def reset(self) -> None:
        self.y_int = 0.0

    def act(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> int:
        g = self.gains
        shifted = d + g.sigma * self.y_int
        alpha_d = math.atan2(shifted, g.Delta)
        self.y_int += self.model.h * g.Delta * d / (g.Delta**2 + shifted**2)
        turn = g.K * wrap_angle(float(alpha_d - alpha))
        turns = self._turns[int(t_a)]
        return min(range(len(turns)), key=lambda m: abs(turns[m] - turn))  # the first of equal misses
