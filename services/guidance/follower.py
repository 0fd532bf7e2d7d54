"""The guidance of one fish on one path: the pure core the guidance service wraps.

It holds the path and the run's progress and turns each pose that starts a step into the
observation of `koi.services.guidance.task.observe`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from koi.services.guidance import path as path_mod
from koi.services.guidance.geometry import FIELDS, Projection
from koi.services.guidance.task import K_MAX, REASON_NAMES, StepObs, observe


@dataclass
class StepResult:
    """Observation of pose k in plain floats: s_k, the reward of pose k, and termination."""

    k: int
    t_a: int
    v: float
    d: float
    alpha: float
    beta: float
    reward: float
    done: bool
    reason: str | None
    at_end: bool
    s_left: float = math.inf
    """Arc length from the projection P to the path's end, m (inf where the end does not count)."""


class Follower:
    """Guidance state of one fish: the path table, the run, the last step pose and progress."""

    def __init__(self, control_points, h: float = 0.5, k_max: int = K_MAX, end_counts: bool = True,
                 table: path_mod.PathTable | None = None):
        self.control_points = np.asarray(control_points, dtype=np.float64)
        self.table = table if table is not None else path_mod.build([self.control_points])
        self.h, self.k_max, self.end_counts = h, k_max, end_counts
        self.run: int | None = None
        self._last: tuple[int, float, float, int] | None = None  # k, x, y, progress index

    def observe(self, run: int, k: int, x: float, y: float, yaw: float) -> StepResult:
        """The observation of pose k of run `run` (m, rad). A new run restarts at k = 0.

        v uses the previous step pose of the same run; if steps were skipped (a lost pose), it is
        the distance over the elapsed steps divided by their duration."""
        if run != self.run or k == 0 or self._last is None:
            self.run, self._last = run, None
        last = self._last
        n_steps = k - last[0] if last is not None else 1
        if last is not None and n_steps <= 0:
            raise ValueError(f"pose k={k} of run {run} is not after k={last[0]}")
        first = last is None
        xp_, yp_, ip_ = (last[1], last[2], last[3]) if last is not None else (x, y, 0)
        x, y, yaw = float(x), float(y), float(yaw)
        try:  # one fish on plain floats: task.observe's float path
            o = observe(self.table, x, y, yaw, k, float(xp_), float(yp_), int(ip_), self.h, self.k_max,
                        self.end_counts, first=first)
        except (ArithmeticError, ValueError):
            # a pose so far out that a float operation raises (an overflow, a domain error): the same
            # code on size-1 arrays, whose IEEE arithmetic gives inf / nan instead (refused downstream)
            with np.errstate(all="ignore"):
                a = observe(self.table, np.array([x]), np.array([y]), np.array([yaw]), np.array([k]), np.array([xp_]),
                            np.array([yp_]), np.array([ip_], dtype=np.int64), self.h, self.k_max, self.end_counts,
                            first=np.array([first]))
            o = StepObs(*(int(f[0]) if f.dtype.kind in "iub" else float(f[0]) for f in (a.t_a, a.v, a.d, a.alpha, a.beta,
                                                                                          a.reward, a.done)),
                        proj=Projection(*(f[0].item() for f in (getattr(a.proj, n) for n in FIELDS))),
                        s_left=float(a.s_left[0]))
        v = o.v / n_steps  # 0 on the first pose seen: nothing to measure from
        self._last = (k, x, y, int(o.proj.i))
        code = int(o.done)
        return StepResult(k, int(o.t_a), v, o.d, o.alpha, o.beta, o.reward, code != 0, REASON_NAMES[code],
                          bool(o.proj.at_end), o.s_left)
