"""Speed of the physics fish: simulated seconds per wall second for N fish in one batch.

Steps N fish under random inputs (seeded) for --steps control steps (h = 0.5 s each, the shipped
model's dt) and prints, per N, the median over --repeats runs of the wall time per step, the
simulated seconds per wall second for one fish (h / wall) and for all N (N h / wall).

    python bench/physics_bench.py [--fish 1 256] [--steps 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.sim.fishmodel import FishModel  # noqa: E402
from koi.services.sim.physics import PhysicsFish  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fish", type=int, nargs="+", default=[1, 256])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    model, X = FishModel.default(), SurrogateModel.default().X
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"numpy {np.__version__}; dt {model.dt} s, h {model.cpg.h} s")
    for n in a.fish:
        rng = np.random.default_rng(0)
        times = []
        for _ in range(a.repeats):
            fish = PhysicsFish(n, model)
            u = X[rng.integers(0, len(X), (a.steps, n))]
            t = time.perf_counter()
            for k in range(a.steps):
                fish.step(u[k])
            times.append((time.perf_counter() - t) / a.steps)
        w = float(np.median(times))
        print(f"N={n:>5}: {w * 1000:8.1f} ms per step; {model.cpg.h / w:8.1f} simulated s per wall s per fish, "
              f"{n * model.cpg.h / w:10.1f} fish-seconds per wall s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
