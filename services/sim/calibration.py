"""The physics fish against Table 1: the physics-fish issue's bounds, checked on the table that
`koi experiment --engine physics` measures (the paper's protocol and fit, `koi.services.sim.fit`).

Bounds (per t_a entry unless said):
- straight swimming: D at u = 0 within 0.8-1.25 x Table 1's (0.15 / 0.17 m per step, so a steady
  straight speed of about 0.24-0.4 m/s);
- every input: D within 0.67-1.5 x Table 1's, and no input swims more than 1.25 x as far per step
  as the straight fish (the mean of its two entries against the mean of u = 0's): a carangiform
  swimmer is fastest straight, and Table 1's D is about the same for every input;
- turning: for every input with |u| >= 0.09 rad the heading change over a full beat
  (A[m][0] + A[m][1]) has the sign of u, grows with |u| on each side, and lies within a factor 1.5
  of Table 1's;
- the speed ramp from rest reaches 90 % within 8 to 25 steps: ln 10 / ln b of the fitted ramp base.
Used by the calibration tests and bench/physics_calibration.py.
"""

from __future__ import annotations

import math

import numpy as np

from koi.services.sim.fishmodel import FishModel
from koi.services.sim.fit import Fit
from koi.services.sim.surrogate import SurrogateModel

STRAIGHT = (0.8, 1.25)  # D at u = 0 over Table 1's
EVERY = (1 / 1.5, 1.5)  # D of every entry over Table 1's
FASTEST = 1.25  # the largest mean D of an input over the straight fish's
RAMP = (8.0, 25.0)  # steps to 90 % of the speed
TURN_FACTOR = 1.5
TURN_FROM = 0.09  # rad: the turn bounds hold for |u| >= this


def experiment_fit(fish_model: FishModel, seed: int = 0) -> Fit:
    """The table the paper's experiment measures on the physics fish (Table 1's inputs)."""
    return experiment_fits(fish_model, [seed])[0]


def experiment_fits(fish_model: FishModel, seeds) -> list[Fit]:
    """The tables of the experiment with each seed (the seed draws the random-input runs), run
    in two batches."""
    from koi.services.sim.experiment import physics_runs, protocols
    from koi.services.sim.fit import fit

    paper = SurrogateModel.default()
    every = protocols(lambda acts: physics_runs(fish_model, paper.X, acts), seeds)
    return [fit(runs, paper.h, paper, f"koi experiment on the physics engine ({fish_model.name})") for runs in every]


def check_bounds(table: SurrogateModel, paper: SurrogateModel | None = None) -> tuple[bool, list[str]]:
    """(all bounds met, what failed) for a fitted table."""
    paper = paper or SurrogateModel.default()
    why = []
    X = table.X
    i0 = int(np.argmin(np.abs(X)))
    ratio = table.D / paper.D
    for t in (0, 1):
        if not STRAIGHT[0] <= ratio[i0, t] <= STRAIGHT[1]:
            why.append(f"u 0 t_a {t}: D {table.D[i0, t]:.3f} m is {ratio[i0, t]:.2f} x Table 1's {paper.D[i0, t]:.2f} "
                       f"(bound {STRAIGHT[0]}-{STRAIGHT[1]})")
    for i, t in zip(*np.nonzero((ratio < EVERY[0]) | (ratio > EVERY[1]))):
        if i != i0:
            why.append(f"u {X[i]:+.2f} t_a {t}: D {table.D[i, t]:.3f} m is {ratio[i, t]:.2f} x Table 1's {paper.D[i, t]:.2f}")
    over = table.D.mean(1) / table.D[i0].mean()
    for i in np.flatnonzero(over > FASTEST):
        why.append(f"u {X[i]:+.2f} swims {over[i]:.2f} x as far per step as the straight fish (bound {FASTEST})")
    ramp = math.log(10) / math.log(table.ramp_base)
    if not RAMP[0] <= ramp <= RAMP[1]:
        why.append(f"90 % of V_max after {ramp:.1f} steps, outside {RAMP}")
    beat, ref = table.A.sum(1), paper.A.sum(1)
    big = np.abs(X) >= TURN_FROM - 1e-9
    for i in np.flatnonzero(big):
        if np.sign(beat[i]) != np.sign(X[i]):
            why.append(f"u {X[i]:+.2f}: beat turn {beat[i]:+.3f} has the wrong sign")
        elif not 1 / TURN_FACTOR <= beat[i] / ref[i] <= TURN_FACTOR:
            why.append(f"u {X[i]:+.2f}: beat turn {beat[i]:+.3f} is {beat[i] / ref[i]:.2f} x Table 1's {ref[i]:+.2f}")
    for side in (X > 0, X < 0):
        idx = np.flatnonzero(big & side)
        idx = idx[np.argsort(np.abs(X[idx]))]
        if np.any(np.diff(np.abs(beat[idx])) <= 0):
            why.append(f"beat turns do not grow with |u| for u {'> 0' if X[idx[0]] > 0 else '< 0'}")
    return not why, why


def summary_line(table: SurrogateModel) -> str:
    """One line: speed, ramp, D against Table 1, beat turns against Table 1, and the verdict."""
    paper = SurrogateModel.default()
    beat = table.A.sum(1)
    i0 = int(np.argmin(np.abs(table.X)))
    ok, why = check_bounds(table, paper)
    return (f"V_max {table.V_max:.3f} m/s, 90 % after {math.log(10) / math.log(table.ramp_base):.1f} steps, "
            f"D {np.round(table.D.mean(1), 3).tolist()} ratio {np.round(table.D.mean(1) / paper.D.mean(1), 2).tolist()}, "
            f"over straight {np.round(table.D.mean(1) / table.D[i0].mean(), 2).tolist()}, beat turns "
            f"{np.round(beat, 2).tolist()} ratio {np.round(beat / paper.A.sum(1), 2).tolist()} | "
            f"{'PASS' if ok else 'FAIL: ' + '; '.join(why)}")
