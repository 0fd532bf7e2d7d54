"""The oracle planner: the MPC's search and cost with the physics fish itself as the model.

At each decision it copies every fish's whole state (body, servos, CPG: `PhysicsFish.snapshot`)
into 7^H planning fish, swims every sequence of H actions on them, and scores the predicted poses
with the MPC's own cost (`koi.services.policy.mpc.score_pose`, `add_terminal_cost`). No camera sees
that state, so it is no deployable policy: it is what a controller could do if it knew the fish
(`bench/physics_headroom.py`), and the privileged teacher of the deploy recipe's physics rounds
(`--physics-teacher oracle`), whose student learns from observations what the oracle decides from
the state.

Batched over N fish in the physics fish's namespace (numpy for the bench's one fish, torch for the
trainer's batch).
"""

from __future__ import annotations

from koi.services.angles import wrap_angle
from koi.services.arrays import array_namespace
from koi.services.policy.mpc import MPCConfig, add_terminal_cost, score_pose
from koi.services.sim.physics import PhysicsFish
from koi.services.sim.surrogate import N_ACTIONS


class OraclePlanner:
    """Plans for the N fish of a `PhysicsFish`; keeps its planning fish between calls."""

    def __init__(self, fish: PhysicsFish, cfg: MPCConfig):
        if cfg.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {cfg.horizon}")
        self.fish, self.cfg = fish, cfg
        self._planners: dict[int, PhysicsFish] = {}
        self._children = None  # the last whole-batch plan's first step: (the state it started from, its 7 N states)

    def _planner(self, n: int) -> PhysicsFish:
        if n not in self._planners:
            f = self.fish
            self._planners[n] = PhysicsFish(n, f.model, xp=f.xp, device=f.device)
        return self._planners[n]

    def plan(self, table, X, i_prev, rows, ids=None):
        """(first action of each fish's least-cost sequence [N], least cost of each first action
        [N, 7]) for the fish `ids` of the batch (all by default; an index array), on the paths
        `rows` of `table` (None: the table's one path), from their progress samples i_prev;
        X: the table's inputs X^m [7] (rad) in the fish's namespace."""
        f = self.fish
        xp = f.xp
        snap = f.snapshot() if ids is None else tuple(s[ids] for s in f.snapshot())
        n = snap[0].shape[0]
        acts = xp.arange(N_ACTIONS, device=f.device)
        cfg = self.cfg
        width = 1
        cost = xp.zeros((n,), dtype=xp.float64, device=f.device)
        alive = xp.ones((n,), dtype=xp.bool, device=f.device)
        d = alpha = cost
        i_last = i_prev
        rows_e = rows
        for j in range(cfg.horizon):
            # every branch followed by its 7 children, the first action slowest
            snap = tuple(_grow(s) for s in snap)
            cost, alive, i_last = _grow(cost), _grow(alive), _grow(i_last)
            rows_e = None if rows_e is None else _grow(rows_e)
            width *= N_ACTIONS
            m = xp.reshape(xp.broadcast_to(acts[None, :], (n * width // N_ACTIONS, N_ACTIONS)), (-1,))
            p = self._planner(n * width)
            p.restore(snap)
            p.step(xp.take(X, m, axis=0))
            x1, y1, yaw1 = p.pose()
            cost, alive, d, alpha, i_last = score_pose(table, cost, alive, x1, y1, wrap_angle(yaw1), i_last, rows_e, j, cfg)
            snap = p.snapshot()
            if j == 0 and ids is None:
                self._children = (self._mark(), snap)
        cost = add_terminal_cost(cost, alive, d, alpha, cfg)
        first = xp.min(xp.reshape(cost, (n, N_ACTIONS, width // N_ACTIONS)), axis=2)
        return xp.argmin(first, axis=1), first

    def _mark(self):
        """What identifies the fish's present state: its head state array and that array's
        in-place version (torch counts those; a step replaces the array)."""
        q = self.fish.q
        return q, getattr(q, "_version", None)

    def step_planned(self, m) -> bool:
        """Swim the fish's step under actions m [N] by taking the states the last plan already swam
        (the physics fish under X^m from the same state), if that plan was of the whole batch from
        the fish's present state and that is knowable (torch); returns whether it did (else the
        caller steps the fish itself)."""
        if self._children is None:
            return False
        (q0, v0), snap = self._children
        q, v = self._mark()
        self._children = None
        if q is not q0 or v is None or v != v0:
            return False
        xp = self.fish.xp
        rows = xp.arange(self.fish.n, device=self.fish.device) * N_ACTIONS + m
        self.fish.restore(tuple(s[rows] for s in snap))
        return True


def _grow(a):
    """[n, ...] -> [7 n, ...], row i repeated 7 times in a row."""
    xp = array_namespace(a)
    return xp.reshape(xp.broadcast_to(a[:, None, ...], (a.shape[0], N_ACTIONS, *a.shape[1:])), (-1, *a.shape[1:]))

