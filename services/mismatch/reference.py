"""The physics fish as the reference simulator (`koi mismatch --engine physics`).

A table cannot say what the physics fish does in closed loop: its servos, body and CPG carry state
from step to step (a turn overshoots into the next, the first steps from rest rock the head). So
each recorded run is replayed on the effect-free physics fish from rest under the run's recorded
actions (all runs in one batch), and each step's simulated arc length and turn, from the replay,
stand in for the table's entries of that step (`data.with_reference`). The effects are then fitted
on top of what the physics fish itself does, exactly as on top of a table.
"""

from __future__ import annotations

import numpy as np

from koi.services.mismatch.data import Steps, with_reference
from koi.services.sim.experiment import physics_runs
from koi.services.sim.surrogate import _sinc

IDLE_M = 3


def replay(fish_model, X, runs, amplitude=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per run: the simulated arc length [K] (m), turn [K] (rad) and the chord's direction off the
    arc's [K] (rad: the head yaws with the beat) of every step k = 0..K-1 of its recorded actions (a
    missing k repeats the command before it; K is the longest run's, so a shorter run's last
    entries repeat its last command). amplitude: the CPG's amplitude target of each run's fish
    [len(runs)] (1 = full, as by default; a battery's drop d is 1 - d)."""
    K = max(int(r.k.max()) + 1 for r in runs)
    acts = np.full((len(runs), K), IDLE_M, dtype=np.int64)
    for i, r in enumerate(runs):
        last = IDLE_M
        by_k = dict(zip(r.k.tolist(), r.m.tolist()))
        for k in range(int(r.k.max()) + 1):
            last = by_k.get(k, last)
            acts[i, k] = last
    poses = physics_runs(fish_model, X, acts, amplitude)
    yaw = np.unwrap(poses[..., 2], axis=1)
    chord = np.hypot(np.diff(poses[..., 0], axis=1), np.diff(poses[..., 1], axis=1))
    turn = np.diff(yaw, axis=1)
    arc = chord / _sinc(turn / 2.0, np)
    direction = np.arctan2(np.diff(poses[..., 1], axis=1), np.diff(poses[..., 0], axis=1))
    rot = np.angle(np.exp(1j * (direction - (yaw[:, :-1] + turn / 2.0))))
    return [(arc[i], turn[i], rot[i]) for i in range(len(runs))]


def replay_distance(fish_model, X, runs, drops) -> np.ndarray:
    """The distance (m) the fish swims over all `runs` (each replayed from rest under its recorded
    actions, up to its own last step) with the beat's amplitude lowered by each of `drops` [D]
    (a battery's amplitude drop): [D]. All runs at every drop in one batch."""
    drops = np.asarray(drops, dtype=np.float64)
    every = list(runs) * len(drops)
    rep = replay(fish_model, X, every, amplitude=np.repeat(1.0 - drops, len(runs)))
    dist = np.array([arc[:int(r.k.max()) + 1].sum() for (arc, _, _), r in zip(rep, every)])
    return dist.reshape(len(drops), len(runs)).sum(1)


def reference_steps(steps: Steps, table, fish_model) -> Steps:
    """`steps` with the physics fish's replayed motion as each step's simulator."""
    rep = replay(fish_model, table.X, steps.runs)
    n = len(steps)
    s_ref, a_ref, rot = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
    for i in range(n):
        arc, turn, r = rep[steps.run[i]]
        k = steps.k[i]
        s_ref[i, 0], a_ref[i, 0], rot[i] = arc[k], turn[k], r[k]
        if k > 0:
            s_ref[i, 1], a_ref[i, 1] = arc[k - 1], turn[k - 1]
    return with_reference(steps, table, s_ref, a_ref, rot)
