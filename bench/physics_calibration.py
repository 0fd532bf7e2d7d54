"""Calibration scan of the physics fish (work in progress; see services/sim/physics.py).

For each body in a small grid it swims 7 fish, one per input X^m held, for --steps steps from
rest and prints the steady speed (m/s, mean of the last 4 steps), the step at which the speed
first reaches 90 % of it, and the heading change per full beat for each input beside Table 1's
(t_a columns added) with their ratio. The calibration bounds of the physics-fish issue: speed
0.25-0.35 m/s, 90 % within 8-25 steps, every |u| >= 0.18 turning with the sign of u, growing
with |u|, within a factor 1.5 of Table 1.

    python bench/physics_calibration.py [--steps 44]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sim.physics import Body, FishModel, PhysicsFish  # noqa: E402
from services.sim.surrogate import SurrogateModel  # noqa: E402


def evaluate(body: Body, steps: int, bias: float = 0.0):
    table = SurrogateModel.default()
    fish = PhysicsFish(7, FishModel(body=body))
    P = [np.stack(fish.pose(), -1)]
    for _ in range(steps):
        fish.step(table.X + bias)
        P.append(np.stack(fish.pose(), -1))
    P = np.array(P)
    v = np.hypot(*np.diff(P[:, 3, :2], axis=0).T) / table.h
    vs = v[-4:].mean()
    k90 = int(np.argmax(v >= 0.9 * vs) + 1)
    dyaw = np.diff(np.unwrap(P[:, :, 2], axis=0), axis=0)[-10:]
    beat = dyaw.reshape(5, 2, 7).sum(1).mean(0)
    return vs, k90, beat, table.A.sum(1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=44)
    a = ap.parse_args()
    grid = itertools.product(((0.16, 0.07, 0.07, 0.143), (0.13, 0.08, 0.08, 0.163)), (0.2, 0.26, 0.32), (0.01, 0.015))
    for lengths, fin, cf in grid:
        t = time.perf_counter()
        body = Body(length=lengths, height=(0.075, 0.055, 0.045, fin), C_f=cf)
        vs, k90, beat, table = evaluate(body, a.steps)
        print(f"lengths {lengths} fin {fin} C_f {cf}: v {vs:.3f} m/s, 90 % at step {k90}, beat turns "
              f"{np.round(beat, 2).tolist()} (Table 1 {np.round(table, 2).tolist()}; ratio "
              f"{np.round(beat / table, 2).tolist()}) [{time.perf_counter() - t:.1f} s]", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
