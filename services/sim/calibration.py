"""The physics fish against Table 1: the issue's calibration bounds, checked on the table that
`koi experiment --engine physics` measures (the paper's protocol and fit, `koi.services.sim.fit`).

Bounds (the physics-fish issue):
- steady speed 0.25-0.35 m/s at f = 1 Hz: the fitted table's V_max (the project's rule, mean D~/h);
- the speed ramp from rest reaches 90 % within 8 to 25 steps: ln 10 / ln b of the fitted ramp base;
- for every input with |u| >= 0.18 rad the heading change over a full beat (A[m][0] + A[m][1]) has
  the sign of u, grows with |u| on each side, and lies within a factor of 1.5 of Table 1's.
Used by the calibration test and bench/physics_calibration.py.
"""

from __future__ import annotations

import math

import numpy as np

from koi.services.sim.fishmodel import FishModel
from koi.services.sim.fit import Fit
from koi.services.sim.surrogate import SurrogateModel

SPEED = (0.25, 0.35)
RAMP = (8.0, 25.0)
TURN_FACTOR = 1.5


def experiment_fit(fish_model: FishModel, seed: int = 0) -> Fit:
    """The table the paper's experiment measures on the physics fish (Table 1's inputs)."""
    from koi.services.sim.experiment import physics_runs, protocol
    from koi.services.sim.fit import fit

    paper = SurrogateModel.default()
    runs = protocol(lambda acts: physics_runs(fish_model, paper.X, acts), seed)
    return fit(runs, paper.h, paper, f"koi experiment on the physics engine ({fish_model.name})")


def check_bounds(table: SurrogateModel, paper: SurrogateModel | None = None) -> tuple[bool, list[str]]:
    """(all bounds met, what failed) for a fitted table."""
    paper = paper or SurrogateModel.default()
    why = []
    if not SPEED[0] <= table.V_max <= SPEED[1]:
        why.append(f"V_max {table.V_max:.3f} m/s outside {SPEED}")
    ramp = math.log(10) / math.log(table.ramp_base)
    if not RAMP[0] <= ramp <= RAMP[1]:
        why.append(f"90 % of V_max after {ramp:.1f} steps, outside {RAMP}")
    X, beat, ref = table.X, table.A.sum(1), paper.A.sum(1)
    big = np.abs(X) >= 0.18 - 1e-9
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
    paper = SurrogateModel.default()
    beat = table.A.sum(1)
    ok, why = check_bounds(table, paper)
    return (f"V_max {table.V_max:.3f} m/s, 90 % after {math.log(10) / math.log(table.ramp_base):.1f} steps, beat turns "
            f"{np.round(beat, 2).tolist()} ratio {np.round(beat / paper.A.sum(1), 2).tolist()}, "
            f"D {np.round(table.D.mean(1), 3).tolist()} | {'PASS' if ok else 'FAIL: ' + '; '.join(why)}")
