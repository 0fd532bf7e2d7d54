"""The path-following task of sections 3.1, 3.5 and 3.6: observation, reward and termination.

Indexing (NOTES.md): pose k starts step k (pose 0 is the start); observation k is computed from
pose k; action k is decided on observation k and moves the fish to pose k+1; the reward of pose
k+1 is r_k. v(k) is measured: |p(k) - p(k-1)| / h, 0 at k = 0.

`observe` is the one implementation of s_k = [t_a, v, d, alpha, beta] and the reward and
termination of a pose; the guidance service and the batched trainer both call it. Beside s_k it
gives s_left, the arc length still ahead of the projection P (m): what a policy that sees the
path's end (`see_end`) reads besides s_k, since s_k holds no distance along the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from koi.services.arrays import SCALAR, array_namespace, dtype_of

from koi.services.guidance import geometry
from koi.services.guidance.geometry import R_E
from koi.services.guidance.path import PathTable

R_B = R_E
"""Reward boundary of eq. 9, metres (the paper uses R_B and R_E for the same boundary)."""
K_MAX = 100
"""Time limit: a run ends at pose K_MAX, after K_MAX actions."""

NOT_DONE, OFF_PATH, END_OF_PATH, TIME_LIMIT = 0, 1, 2, 3
REASON_NAMES = {NOT_DONE: None, OFF_PATH: "off_path", END_OF_PATH: "end_of_path", TIME_LIMIT: "time_limit"}
OBS_ORDER = ("t_a", "v", "d", "alpha", "beta")
"""Order of the observation vector s_k."""


def reward(d, R_B: float = R_B):
    """Eq. 9: 1 - |d| / R_B while |d| < R_B, else -1 (d in m)."""
    xp = array_namespace(d)
    e = xp.abs(d)
    return xp.where(e < R_B, 1.0 - e / R_B, -xp.ones_like(e))


def termination(d, k, at_end, k_max: int = K_MAX, R_E: float = R_E, end_counts=True):
    """Why the run ends at pose k: OFF_PATH (|d| >= R_E) before END_OF_PATH (the projection
    reached the path's end point) before TIME_LIMIT (k >= k_max); NOT_DONE otherwise. Integer
    codes shaped like d. end_counts=False ignores the end (an open-water line in training)."""
    xp = array_namespace(d)
    code = xp.where(k >= k_max, TIME_LIMIT, NOT_DONE)
    if end_counts:
        code = xp.where(at_end, END_OF_PATH, code)
    return xp.where(xp.abs(d) >= R_E, OFF_PATH, code)


def end_ahead(table: PathTable, i, rows=None, end_counts=True):
    """s_left: the arc length from the projection P (nearest sample i) to the path's end, m
    (`geometry.arc_left`); inf where the end does not count (end_counts False: open water)."""
    left = geometry.arc_left(table, i, rows)
    if end_counts:
        return left
    xp = array_namespace(left)
    return math.inf if xp is SCALAR else xp.full_like(left, math.inf)


@dataclass
class StepObs:
    """Everything guidance derives from the pose that starts step k, each field shaped [N]."""

    t_a: object
    v: object
    d: object
    alpha: object
    beta: object
    reward: object  # reward of this pose (0 at k = 0)
    done: object  # termination code (NOT_DONE, OFF_PATH, ...)
    proj: geometry.Projection
    s_left: object = None  # arc length from P to the path's end, m (inf where the end does not count)

    def vector(self):
        """s_k as an [N, 5] array in OBS_ORDER (one fish on floats: a list of 5)."""
        xp = array_namespace(self.d)
        return xp.stack([xp.astype(self.t_a, dtype_of(self.d)), self.v, self.d, self.alpha, self.beta], axis=-1)


def observe(table: PathTable, x, y, yaw, k, x_prev, y_prev, i_prev, h: float = 0.5,
            k_max: int = K_MAX, end_counts=True, first=None, rows=None) -> StepObs:
    """Observation, reward and termination of pose k = (x, y, yaw) (m, rad), all shaped [N].

    x_prev, y_prev: the pose that started step k-1 (ignored where k == 0); i_prev: the sample
    index of the previous projection (ignored where first). first: where to search the whole
    path instead of the window (default: where k == 0), an array or one bool for all. rows: the path of each fish in the table
    (default: fish n follows path n).
    """
    xp = geometry.namespace_of(x, table)
    if first is None:
        first = k == 0
    if isinstance(first, bool):  # one answer for every fish: no data-dependent branch (compilable)
        proj = geometry.locate(table, x, y, rows) if first else geometry.project(table, x, y, i_prev, rows)
    elif geometry.is_line(table) or not bool(xp.any(first)):
        proj = geometry.project(table, x, y, i_prev, rows)  # on a line the window plays no part
    elif bool(xp.all(first)):
        proj = geometry.locate(table, x, y, rows)
    else:
        windowed, whole = geometry.project(table, x, y, i_prev, rows), geometry.locate(table, x, y, rows)
        proj = geometry.Projection(*(xp.where(first, getattr(whole, f), getattr(windowed, f))
                                     for f in geometry.FIELDS))
    d = geometry.signed_distance(x, y, proj)
    qx, qy = geometry.lookahead(table, x, y, proj, rows)
    alpha, beta = geometry.angles(x, y, yaw, qx, qy, proj)
    zero = k == 0
    v = xp.where(zero, xp.zeros_like(x), xp.sqrt((x - x_prev) ** 2 + (y - y_prev) ** 2) / h)
    r = xp.where(zero, xp.zeros_like(x), reward(d))
    done = termination(d, k, proj.at_end, k_max, end_counts=end_counts)
    return StepObs(k % 2, v, d, alpha, beta, r, done, proj, end_ahead(table, proj.i, rows, end_counts))
