"""Headroom on the physics fish: how well could a controller follow paths if it knew the fish?

On `koi eval`'s outside-check curves (seeds, degrees 6, 10, 8, starts 0.05-0.2 m to either side,
heading within 0.3 rad) the physics fish, seen without the camera, is steered by

- LOS (the shipped gains, its actuator model Table 1),
- the MPC reference planning with Table 1 (`koi.services.policy.mpc`, horizon 2), and
- an oracle MPC that plans with the physics fish itself: at every step it copies the fish's whole
  state (body, servos, CPG) into a batch of 7^H physics fish, swims every sequence of H actions,
  and scores them with the MPC's own cost (`mpc.score_pose`, `add_terminal_cost`). It is no
  deployable policy (a camera sees none of that state); it measures what the surrogate's table
  cannot tell a controller.

Prints e_bar per curve and the mean per controller.

    python bench/physics_headroom.py [--seeds 100] [--curves 2] [--repeats 3] [--horizon 2]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.loop import run_episodes_physics  # noqa: E402
from koi.services.policy.learn.evaluate import eval_curves  # noqa: E402
from koi.services.policy.los import LOSPolicy  # noqa: E402
from koi.services.policy.mpc import MPCConfig, MPCPolicy  # noqa: E402
from koi.services.policy.oracle import OraclePlanner  # noqa: E402
from koi.services.sim.fishmodel import FishModel  # noqa: E402
from koi.services.sim.physics import PhysicsFish  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


class OracleMPC(MPCPolicy):
    """The oracle planner (`koi.services.policy.oracle`) for one fish of the batch; MPCPolicy's
    path, pose and progress bookkeeping."""

    sees_fish = True

    def __init__(self, model: SurrogateModel, cfg: MPCConfig):
        super().__init__(model, cfg)
        self.name = "oracle"

    def see_fish(self, fish: PhysicsFish, i: int) -> None:
        self.fish, self.i = fish, i

    def act(self, t_a, v, d, alpha, beta) -> int:
        self.project_pose()
        if getattr(self, "planner", None) is None or self.planner.fish is not self.fish:
            self.planner = OraclePlanner(self.fish, self.cfg)
        best, _ = self.planner.plan(self.table, self.model.X, np.array([self.i_prev]), None, np.array([self.i]))
        return int(best[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100])
    ap.add_argument("--curves", type=int, default=2, help="curves of each degree per seed")
    ap.add_argument("--repeats", type=int, default=3, help="starts per curve")
    ap.add_argument("--horizon", type=int, default=2)
    a = ap.parse_args()
    table, fm = SurrogateModel.default(), FishModel.default()
    cfg = MPCConfig(horizon=a.horizon)
    makers = {"los": lambda: LOSPolicy(), "mpc (Table 1)": lambda: MPCPolicy(table, cfg),
              "oracle (physics fish)": lambda: OracleMPC(table, cfg)}
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}; "
          f"seeds {a.seeds}, {a.curves} curves per degree, {a.repeats} starts, horizon {a.horizon}, no camera")
    res: dict = {k: [] for k in makers}
    t0 = time.perf_counter()
    for seed in a.seeds:
        for ci, (label, P, starts) in enumerate(eval_curves(seed, a.curves, a.repeats, offset=(0.05, 0.2), heading=0.3)):
            tasks = [(P, st, make()) for make in makers.values() for st in starts]
            recs = run_episodes_physics(fm, table, tasks, None, ci)
            row = []
            for j, name in enumerate(makers):
                e = [r["e_bar"] for r in recs[j * len(starts):(j + 1) * len(starts)]]
                res[name] += e
                row.append(f"{name} {np.mean(e):.4f}")
            print(f"seed {seed} {label}: " + ", ".join(row), flush=True)
    print(f"\nmean e_bar (m) over {len(res['los'])} runs ({time.perf_counter() - t0:.0f} s):")
    for name, e in res.items():
        print(f"  {name:<24} {np.mean(e):.4f}   ratio to LOS {np.mean(e) / np.mean(res['los']):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
