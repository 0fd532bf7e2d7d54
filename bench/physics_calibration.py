"""Calibration check (and scan) of the physics fish against Table 1's bounds.

Runs the paper's experiment (`koi experiment --engine physics`: 7 inputs x 5 held runs of 23 steps
from rest, 3 random runs of 59 steps, one batch) on a fish model for each seed, fits the table by
the project's rule and checks the physics-fish issue's bounds on it (services/sim/calibration.py):
D at u = 0 within 0.8-1.25 x Table 1, every D within 0.67-1.5 x, no input more than 1.25 x as far
per step as u = 0, the beat turn of every |u| >= 0.09 with the sign of u, growing with |u| and
within 1.5 x Table 1's, 90 % of the speed within 8-25 steps. Prints the fitted table (D and the
per-half-beat A beside Table 1's) for the first seed and one summary line per seed.

    python bench/physics_calibration.py [--fish-model FILE] [--seeds 0 1 2 3] [--strong-servo]
    python bench/physics_calibration.py --scan [--part I N]

--strong-servo also fits the same fish with servos ten times as strong (the earlier flaw's cause:
strokes followed at full speed). --scan varies the calibrated parameters (servo stall torque and
gain, the separation scale w_sep, the head's C_D) around the model's values, one line each.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.sim.calibration import check_bounds, experiment_fit, experiment_fits, summary_line  # noqa: E402
from koi.services.sim.experiment import table_text  # noqa: E402
from koi.services.sim.fishmodel import FishModel  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fish-model", metavar="FILE")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--strong-servo", action="store_true")
    ap.add_argument("--scan", action="store_true")
    ap.add_argument("--part", type=int, nargs=2, default=(0, 1), metavar=("I", "N"),
                    help="with --scan: run every N-th setting from the I-th (to split a scan over processes)")
    a = ap.parse_args()
    model = FishModel.load(a.fish_model) if a.fish_model else FishModel.default()
    b, s = model.body, model.servo
    if not a.scan:
        ok_all = True
        print(f"fish model: {model.source}")
        t = time.perf_counter()
        fits = experiment_fits(model, a.seeds)
        print(f"{len(a.seeds)} seed(s) in {time.perf_counter() - t:.1f} s")
        for i, (seed, f) in enumerate(zip(a.seeds, fits)):
            if i == 0:
                print(table_text(f, SurrogateModel.default()))
            ok, _ = check_bounds(f.model)
            ok_all &= ok
            print(f"seed {seed}: {summary_line(f.model)}", flush=True)
        if a.strong_servo:
            strong = dataclasses.replace(model, servo=dataclasses.replace(s, stall_torque=10 * s.stall_torque))
            print(f"servos 10 x as strong, seed {a.seeds[0]}: {summary_line(experiment_fit(strong, a.seeds[0]).model)}")
        return 0 if ok_all else 1
    grid = itertools.product((0.85, 1.0, 1.15), (0.8, 1.0, 1.25), (0.8, 1.0, 1.25), (0.75, 1.0, 1.25))
    for i, (st, gain, ws, cd) in enumerate(grid):
        if i % a.part[1] != a.part[0]:
            continue
        m = dataclasses.replace(model, body=dataclasses.replace(b, w_sep=b.w_sep * ws, C_D_head=b.C_D_head * cd),
                                servo=dataclasses.replace(s, stall_torque=s.stall_torque * st, gain=s.gain * gain))
        print(f"stall x{st} gain x{gain} w_sep x{ws} C_D x{cd}: " + summary_line(experiment_fit(m).model), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
