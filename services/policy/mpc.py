"""The model-predictive reference controller: a look-ahead over action sequences with the surrogate.

At step k the controller knows the pose that starts the step (x, y, yaw), the path and its own
previous action. It simulates every sequence of `horizon` actions (7^2 = 49 pairs by default)
with the surrogate table and its effects (`koi.services.sim.effects.advance`, the sim's own step),
measures each predicted pose with guidance's own geometry (`koi.services.guidance.geometry`: the
same projection, d and alpha as the observation, searched in a narrower window, PLAN_BACK and
PLAN_AHEAD), and applies the first action of the sequence of least cost

    J = sum_j |d_j| + heading_weight * |alpha_H - atan(d_H / Delta)| * Delta,

the predicted distances to the path (m: e_bar is their mean) plus a terminal term that prices the
last predicted heading against the line-of-sight heading towards the path (rad, times Delta in m,
so it is a distance too): without it a 2-step horizon happily points the fish across the path.
A sequence that leaves the path (|d| >= R_E) costs R_E per remaining step on top, the worst case.
A sequence whose predicted pose reaches the path's end has ended there, as the run does
(`task.termination`): that pose's |d| (its distance to the end point) is its last term, with no
terminal heading term. Charging the poses past the end as well made the plan near the end
swerve to stay close to the end point, and the run's last pose then landed beside it (on
`koi eval`'s curves with starts 0.05-0.2 m either side, the 2-step plan's mean e_max went from
0.132 to 0.129 m and its e_bar from 0.895 to 0.867 of LOS's).

The model is exact on the surrogate fish (the same table and effects); on the physics fish or the
robot it is the controller's model of them, as LOS's table is LOS's. It needs the pose and the
path, which a policy of observations does not get: the loops hand them to it through
`set_path` and `see_pose` (`needs_pose`), and the policy service subscribes to the fish's path and
pose to do the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from array_api_compat import device

from koi.services.arrays import array_namespace

from koi.services.angles import wrap_angle
from koi.services.guidance import path as path_mod
from koi.services.guidance import geometry
from koi.services.guidance.geometry import R_E
from koi.services.sim.effects import StepState, advance
from koi.services.sim.surrogate import N_ACTIONS, SurrogateModel


PLAN_BACK = 0.1
PLAN_AHEAD = 0.5
"""The projection window of a predicted pose, m behind and ahead of its parent's projection: one
step moves the fish <= 0.17 m, so guidance's wider window (0.3 / 0.8 m) only costs time here."""


@dataclass(frozen=True)
class MPCConfig:
    """horizon: steps looked ahead (each sequence is `horizon` actions; 7^horizon sequences);
    heading_weight (-) and Delta (m): the terminal line-of-sight heading term (see the module
    docstring)."""

    horizon: int = 2
    heading_weight: float = 0.25
    Delta: float = 0.2


def plan(table: path_mod.PathTable, model_D, model_A, ramp_base: float, h: float, effects, x, y, yaw, k, m_prev,
         turn_prev, i_prev, rows, cfg: MPCConfig):
    """(first action of each fish's least-cost sequence [N], least cost of each first action [N, 7]).

    Batched over N fish in any array namespace (numpy for one fish in the loops and the service,
    torch for the trainer's teacher): poses x, y, yaw [N] (m, rad) starting step k [N], the
    previous action m_prev and turn turn_prev (rad) [N], the progress sample i_prev [N] and the path
    row of each fish in `table` [N]; model_D/model_A: the [7, 2] tables, or [N, 7, 2] with one per
    fish (the trainer's teacher knows each fish's randomised table); `effects` likewise may hold a
    parameter per fish ([N], e.g. the trainer's randomised recoil). The sequences are a tree:
    step j simulates 7^(j+1) branches per fish, each step once (7 + 49 poses for 2 steps)."""
    xp = array_namespace(x)
    n = x.shape[0]
    acts = xp.arange(N_ACTIONS, dtype=xp.int64, device=device(x))

    def grow(a, width):  # [N * width] -> [N * width * 7], each branch followed by its 7 children
        return xp.reshape(xp.broadcast_to(xp.reshape(a, (n * width, 1)), (n * width, N_ACTIONS)), (-1,))

    per_fish = model_D.ndim == 3
    per_fish_effects = effects.per_fish  # e.g. the trainer's randomised recoil: one value per fish
    fid = xp.arange(n, dtype=xp.int64, device=device(x))
    xs, ys, yaws, kk, m_last, turn_last, i_last, rows_e = x, y, yaw, k, m_prev, turn_prev, i_prev, rows
    cost = xp.zeros_like(x)
    alive = xp.ones_like(x, dtype=xp.bool)
    d = alpha = cost
    width = 1
    for j in range(cfg.horizon):
        xs, ys, yaws, kk, m_last, turn_last, i_last, rows_e, cost, alive, fid = (
            grow(a, width) for a in (xs, ys, yaws, kk, m_last, turn_last, i_last, rows_e, cost, alive, fid))
        m = xp.reshape(xp.broadcast_to(acts[None, :], (n * width, N_ACTIONS)), (-1,))
        width *= N_ACTIONS
        st = StepState(kk, m_last, turn_last, xp.astype(kk, xs.dtype) * h)
        D, A = (model_D[fid], model_A[fid]) if per_fish else (model_D, model_A)
        eff = effects.take(fid) if per_fish_effects else effects
        x1, y1, yaw1, turn = advance(xs, ys, yaws, m, st, D, A, ramp_base, h, eff)
        yaw1 = wrap_angle(yaw1)
        cost, alive, d, alpha, i1 = score_pose(table, cost, alive, x1, y1, yaw1, i_last, rows_e, j, cfg)
        xs, ys, yaws, m_last, turn_last, i_last, kk = x1, y1, yaw1, m, turn, i1, kk + 1
    cost = add_terminal_cost(cost, alive, d, alpha, cfg)
    first = xp.min(xp.reshape(cost, (n, N_ACTIONS, width // N_ACTIONS)), axis=2)
    return xp.argmin(first, axis=1), first


def score_pose(table: path_mod.PathTable, cost, alive, x, y, yaw, i_last, rows, j: int, cfg: MPCConfig):
    """Predicted pose j (0-based; x, y, yaw in m, rad) of each sequence against the path: projected
    in the planning window (PLAN_BACK, PLAN_AHEAD) from sample i_last, and J's term for it: |d|, or
    R_E for this and every remaining step once the sequence has left the path. A sequence that has
    left the path or reached its end is no longer alive: its later poses cost nothing more. Returns
    the new (cost, alive) and the pose's d (m), alpha (rad) and sample index."""
    xp = array_namespace(x)
    proj = geometry.project(table, x, y, i_last, rows, PLAN_BACK, PLAN_AHEAD)
    d = geometry.signed_distance(x, y, proj)
    alpha = wrap_angle(yaw - geometry.path_angle(proj))
    off = xp.abs(d) >= R_E
    here = xp.minimum(xp.abs(d), R_E * xp.ones_like(d)) + xp.where(off, R_E * (cfg.horizon - j - 1), 0.0)
    return cost + xp.where(alive, here, xp.zeros_like(here)), alive & ~off & ~proj.at_end, d, alpha, proj.i


def add_terminal_cost(cost, alive, d, alpha, cfg: MPCConfig):
    """J's terminal line-of-sight heading term for the last predicted pose (d in m, alpha in rad)
    of the sequences still on the path."""
    if not cfg.heading_weight:
        return cost
    xp = array_namespace(d)
    want = xp.atan2(d, cfg.Delta * xp.ones_like(d))
    term = cfg.heading_weight * cfg.Delta * xp.abs(wrap_angle(want - alpha))
    return cost + xp.where(alive, term, xp.zeros_like(term))


class MPCPolicy:
    """Look-ahead control on the surrogate; the Policy interface plus `set_path` and `see_pose`."""

    version = "1"
    needs_pose = True

    def __init__(self, model: SurrogateModel | None = None, cfg: MPCConfig = MPCConfig()):
        if cfg.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {cfg.horizon}")
        self.model = model or SurrogateModel.default()
        self.cfg = cfg
        self.name = f"mpc/{self.version}"
        self.table: path_mod.PathTable | None = None
        self.pose: tuple[int, float, float, float] | None = None  # k, x, y, yaw
        self.reset()

    def reset(self) -> None:
        self.m_prev, self.turn_prev, self.i_prev, self.k_prev = -1, 0.0, 0, None

    def set_path(self, control_points) -> None:
        """The path to follow (control points [n+1, 2], m)."""
        self.table = path_mod.build([np.asarray(control_points, dtype=np.float64)])
        self.reset()

    def see_pose(self, k: int, x: float, y: float, yaw: float) -> None:
        """The pose (m, rad) that starts step k; `act` decides on the last one seen."""
        self.pose = (int(k), float(x), float(y), float(yaw))

    def project_pose(self):
        """The last pose seen, projected on the path (a run's first decision searches the whole
        path); sets i_prev and k_prev. Returns the pose as arrays of one: K, X, Y, YAW."""
        if self.table is None or self.pose is None:
            raise RuntimeError("the MPC policy needs the path (set_path) and the pose (see_pose) before act")
        k, x, y, yaw = self.pose
        X, Y, YAW, K = np.array([x]), np.array([y]), np.array([yaw]), np.array([k])
        first = self.k_prev is None or k <= self.k_prev
        proj = geometry.locate(self.table, X, Y) if first else geometry.project(self.table, X, Y, np.array([self.i_prev]))
        self.i_prev, self.k_prev = int(proj.i[0]), k
        return K, X, Y, YAW

    def act(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> int:
        K, X, Y, YAW = self.project_pose()
        mod = self.model
        m_prev, turn_prev = np.array([self.m_prev]), np.array([self.turn_prev])
        best, _ = plan(self.table, mod.D, mod.A, mod.ramp_base, mod.h, mod.effects, X, Y, YAW, K, m_prev, turn_prev,
                       np.array([self.i_prev]), np.zeros(1, dtype=np.int64), self.cfg)
        m = int(best[0])
        # what the model says this step turns: the next plan's state (yaw inertia, delay)
        st = StepState(K, m_prev, turn_prev, K * mod.h)
        *_, turn = advance(X, Y, YAW, np.array([m]), st, mod.D, mod.A, mod.ramp_base, mod.h, mod.effects)
        self.m_prev, self.turn_prev = m, float(turn[0])
        return m
