"""The physics fish as the reference simulator (`koi mismatch --engine physics`).

A table cannot say what the physics fish does in closed loop: its servos, body and CPG carry state
from step to step (a turn overshoots into the next, the first steps from rest rock the head). So
each recorded run is replayed on the effect-free physics fish from rest under the run's recorded
actions (all runs in one batch), and each step's simulated arc length and turn, from the replay,
stand in for the table's entries of that step (`data.with_reference`). The effects are then fitted
on top of what the physics fish itself does, exactly as on top of a table.

The replay is seen as the recording is: sampled at the recorded frames' times (each frame placed
at its fraction of the recorded step it falls in) and read by the same local fit of the poses
(`data.fit_pose`) at the same action stamps. The fit averages a head that yaws with the beat and a
turn that bends within a step; read off the replay's exact step boundaries instead, it differed
from the measured steps by 5-17 mrad per action on noise-free effect-free sessions (a per-action
"table misfit" that was the measurement's, not the fish's).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from koi.services.mismatch.data import TAUS, RunData, Steps, Track, fit_pose, with_reference
from koi.services.sim.experiment import physics_runs
from koi.services.sim.surrogate import _sinc

IDLE_M = 3


def run_actions(runs) -> np.ndarray:
    """The recorded actions as replay inputs [len(runs), K] (indices m): a missing k repeats the
    command before it; K is the longest run's, so a shorter run's last entries repeat its last one."""
    K = max(int(r.k.max()) + 1 for r in runs)
    acts = np.full((len(runs), K), IDLE_M, dtype=np.int64)
    for i, r in enumerate(runs):
        last = IDLE_M
        by_k = dict(zip(r.k.tolist(), r.m.tolist()))
        for k in range(int(r.k.max()) + 1):
            last = by_k.get(k, last)
            acts[i, k] = last
    return acts


def replay(fish_model, X, runs, amplitude=None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per run: the simulated arc length [K] (m), turn [K] (rad) and the chord's direction off the
    arc's [K] (rad: the head yaws with the beat) of every step k = 0..K-1 of its recorded actions
    (`run_actions`), from the replay's exact step boundaries. amplitude: the CPG's amplitude target
    of each run's fish [len(runs)] (1 = full, as by default; a battery's drop d is 1 - d)."""
    poses = physics_runs(fish_model, X, run_actions(runs), amplitude)
    yaw = np.unwrap(poses[..., 2], axis=1)
    arc, turn, rot = arc_turn_rot(poses[:, :-1, 0], poses[:, :-1, 1], yaw[:, :-1], poses[:, 1:, 0], poses[:, 1:, 1], yaw[:, 1:])
    return [(arc[i], turn[i], rot[i]) for i in range(len(runs))]


def arc_turn_rot(x0, y0, yaw0, x1, y1, yaw1):
    """A step from pose 0 to pose 1 (m, continuous heading rad) as the table draws it: its arc
    length (m), turn (rad), and how far (rad) the chord points off the arc's chord direction."""
    turn = yaw1 - yaw0
    dx, dy = x1 - x0, y1 - y0
    arc = np.hypot(dx, dy) / _sinc(turn / 2.0, np)
    return arc, turn, np.angle(np.exp(1j * (np.arctan2(dy, dx) - (yaw0 + turn / 2.0))))


def replay_tracks(fish_model, X, runs: list[RunData], delays=(0.0,)) -> list[list[Track]]:
    """Each run replayed from rest (at the origin, heading +x) under its recorded actions, once
    for each command delay of `delays` (s; all in one batch), and sampled at its recorded frames'
    times: a frame a fraction f through recorded step k (from its action's stamp to the next
    one's) is the replay's pose at (k + f) h, interpolated between the integration substeps;
    frames before the first action see the fish at rest, frames after the last one go on at h a
    step. Returns tracks[delay][run]."""
    h, dt = fish_model.cpg.h, fish_model.dt
    acts = run_actions(runs)
    n = len(runs)
    P = physics_runs(fish_model, X, np.tile(acts, (len(delays), 1)), every_substep=True,
                     delay=np.repeat(np.asarray(delays, dtype=np.float64), n))  # [D n, K S + 1, 3]
    yaw = np.unwrap(P[..., 2], axis=1)
    grid = np.arange(P.shape[1]) * (h / int(round(h / dt)))  # s from the first action
    times = []
    for r in runs:
        tf = r.frames.t
        j = np.searchsorted(r.t, tf, side="right") - 1  # the recorded action in force (-1: none yet)
        jc = np.clip(j, 0, len(r.t) - 1)
        nxt = np.minimum(jc + 1, len(r.t) - 1)
        whole = (j >= 0) & (jc + 1 < len(r.t)) & (r.k[nxt] == r.k[jc] + 1)
        dur = np.where(whole, r.t[nxt] - r.t[jc], h)
        tr = np.where(j >= 0, r.k[jc] * h + (tf - r.t[jc]) / dur * h, 0.0)
        times.append(np.clip(tr, 0.0, grid[-1]))
    return [[Track(r.frames.t, np.interp(tr, grid, P[d * n + i, :, 0]), np.interp(tr, grid, P[d * n + i, :, 1]),
                   np.interp(tr, grid, yaw[d * n + i])) for i, (r, tr) in enumerate(zip(runs, times))]
            for d in range(len(delays))]


def replay_distance(fish_model, X, runs, drops) -> np.ndarray:
    """The distance (m) the fish swims over all `runs` (each replayed from rest under its recorded
    actions, up to its own last step) with the beat's amplitude lowered by each of `drops` [D]
    (a battery's amplitude drop): [D]. All runs at every drop in one batch."""
    drops = np.asarray(drops, dtype=np.float64)
    every = list(runs) * len(drops)
    rep = replay(fish_model, X, every, amplitude=np.repeat(1.0 - drops, len(runs)))
    dist = np.array([arc[:int(r.k.max()) + 1].sum() for (arc, _, _), r in zip(rep, every)])
    return dist.reshape(len(drops), len(runs)).sum(1)


LAG_GRID = np.array([0.0, 0.04, 0.1, 0.15, 0.2, 0.3, 0.45])
"""Command delays (s) the runs are also replayed at: an `actuation_delay` is then the physics fish's
own (its command reaching the CPG late, the beat going on), interpolated between these."""


def reference_steps(steps: Steps, table, fish_model) -> Steps:
    """`steps` with the physics fish's replayed motion, read as the recording is read
    (`replay_tracks` and `data.fit_pose` at the same times), as each step's simulator: the arc
    length and turn of the step and of the one before it (`data.with_reference`), the chord's
    direction, and the replay's own path within the step (`Steps.shape`: where the replay is at
    each of `data.TAUS` off the arc its start, arc length and turn draw, in the start's body frame).
    The same for the fish with each command delay of `LAG_GRID` (`Steps.lag_grid`, `lag_refs`)."""
    per_lag = [_reference(steps, table, tracks) for tracks in replay_tracks(fish_model, table.X, steps.runs, LAG_GRID)]
    out = per_lag[0]
    out.lag_grid = LAG_GRID.copy()
    out.lag_refs = tuple(np.stack([getattr(o, f) for o in per_lag]) for f in ("D", "A", "rot", "shape"))
    return out


def _reference(steps: Steps, table, tracks: list[Track]) -> Steps:
    """`steps` with the replayed `tracks` (one per run) as their simulator (reference_steps)."""
    from koi.services.mismatch.model import Fitter

    n, S = len(steps), len(TAUS)
    s_ref, a_ref, rot = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
    start = np.zeros((n, 3))
    along = np.zeros((n, S, 3))
    for ri, (r, track) in enumerate(zip(steps.runs, tracks)):
        sel = np.flatnonzero(steps.run == ri)
        if len(sel) == 0:
            continue
        # the replay's fitted pose at every stamp of the run, and its steps k -> k + 1
        x, y, yaw, _ = fit_pose(track, r.t)
        at = {int(k): i for i, k in enumerate(r.k)}
        for col, dk in ((0, 0), (1, -1)):
            k = steps.k[sel] + dk
            i0 = np.array([at.get(int(kk), -1) for kk in k])
            i1 = np.array([at.get(int(kk) + 1, -1) for kk in k])
            good = (k >= 0) & (i0 >= 0) & (i1 >= 0)
            i0, i1 = np.where(good, i0, 0), np.where(good, i1, 0)
            arc, turn, r_ = arc_turn_rot(x[i0], y[i0], yaw[i0], x[i1], y[i1], yaw[i1])
            s_ref[sel, col] = np.where(good, arc, 0.0)
            a_ref[sel, col] = np.where(good, turn, 0.0)
            if col == 0:
                rot[sel] = np.where(good, r_, 0.0)
                start[sel] = np.stack([x[i0], y[i0], yaw[i0]], -1)
        t0 = steps.t0[sel] + r.t_session0
        xs, ys, yaws, _ = fit_pose(track, t0[:, None] + TAUS[None, :] * steps.dt[sel, None])
        along[sel] = np.stack([xs, ys, yaws], -1)
    out = with_reference(steps, table, s_ref, a_ref, rot)
    # the replay's own steps, drawn by the arc from its own start: what the arc leaves out is the shape
    rs = replace(out, x0=start[:, 0], y0=start[:, 1], yaw0=start[:, 2])
    px, py, pyaw = Fitter(table, rs, 0.0).predict({})
    ex, ey = along[..., 0] - px, along[..., 1] - py
    c, s_ = np.cos(start[:, 2])[:, None], np.sin(start[:, 2])[:, None]
    out.shape = np.stack([c * ex + s_ * ey, -s_ * ex + c * ey, along[..., 2] - pyaw], -1)
    return out
