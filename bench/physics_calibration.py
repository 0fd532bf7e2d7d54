"""Calibration check (and scan) of the physics fish against Table 1's bounds.

Runs the paper's experiment (`koi experiment --engine physics`: 7 inputs x 5 held runs of 23 steps
from rest, 3 random runs of 59 steps, one batch) on a fish model, fits the table by the project's
rule and checks the physics-fish issue's bounds on it (services/sim/calibration.py): V_max
0.25-0.35 m/s, 90 % of the speed within 8-25 steps, every |u| >= 0.18 turning over a full beat with
the sign of u, growing with |u| and within a factor 1.5 of Table 1's.

    python bench/physics_calibration.py [--fish-model FILE] [--scan]

--scan varies the calibrated parameters around the model's values and prints one line each.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.sim.calibration import check_bounds, experiment_fit, summary_line  # noqa: E402
from koi.services.sim.experiment import table_text  # noqa: E402
from koi.services.sim.fishmodel import FishModel  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fish-model", metavar="FILE")
    ap.add_argument("--scan", action="store_true")
    ap.add_argument("--part", type=int, nargs=2, default=(0, 1), metavar=("I", "N"),
                    help="with --scan: run every N-th setting from the I-th (to split a scan over processes)")
    a = ap.parse_args()
    model = FishModel.load(a.fish_model) if a.fish_model else FishModel.default()
    if not a.scan:
        t = time.perf_counter()
        f = experiment_fit(model)
        print(f"fish model: {model.source} ({time.perf_counter() - t:.1f} s)")
        print(table_text(f, SurrogateModel.default()))
        ok, why = check_bounds(f.model)
        print("bounds: " + ("PASS" if ok else "FAIL: " + "; ".join(why)))
        return 0 if ok else 1
    b, s = model.body, model.servo
    grid = itertools.product((0.9, 1.0, 1.1), (0.8, 1.0, 1.25), (0.8, 1.0, 1.25), (0.8, 1.0, 1.2))
    for i, (span, ws, cd, bias) in enumerate(grid):
        if i % a.part[1] != a.part[0]:
            continue
        m = dataclasses.replace(model, body=dataclasses.replace(b, fin_span=b.fin_span * span, w_sep=b.w_sep * ws,
                                                                C_D_head=b.C_D_head * cd),
                                servo=dataclasses.replace(s, bias=tuple(x * bias for x in s.bias)))
        print(f"span x{span} w_sep x{ws} C_D x{cd} bias x{bias}: " + summary_line(experiment_fit(m).model), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
