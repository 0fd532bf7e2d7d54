"""Where a run's e_max lies: the last pose (the one whose projection reached the path's end, so its
|d| is the distance to the end point) against the rest, for policies, LOS and the MPC on the
surrogate, on `bench/deploy_bench.py`'s curves and starts (`koi eval`'s curves of each evaluation
seed, 5 starts 0.05-0.2 m to either side, heading within 0.3 rad).

Prints per controller: mean e_max, the last pose's mean and median |d|, in how many runs e_max
is at the last pose (and larger than the start's own offset), and the mean of e_max less the
start's |d| (what the controller added to the start's offset).

    python bench/last_pose.py [DIR/policy.pt ...] [--eval-seeds 100 101 102 103 104] [--mpc] [--blind]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.loop import run_episode  # noqa: E402
from koi.services.policy.learn.evaluate import eval_curves  # noqa: E402
from koi.services.policy.learned import load_policy_file  # noqa: E402
from koi.services.policy.los import LOSPolicy  # noqa: E402
from koi.services.policy.mpc import MPCPolicy  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


class Blind:
    """A learned policy run as a caller that knows only `obs` runs it: s_left is never handed over."""

    see_end = False

    def __init__(self, policy):
        self.policy, self.name = policy, policy.name

    def reset(self):
        self.policy.reset()

    def act(self, *obs):
        return self.policy.act(*obs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policies", nargs="*", help="policy.pt or policy.onnx files")
    ap.add_argument("--eval-seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--mpc", action="store_true", help="the MPC too (slower)")
    ap.add_argument("--blind", action="store_true", help="each policy also as a caller that feeds it only obs "
                    "would run it: never handed s_left (its input stays at the far default)")
    a = ap.parse_args()
    model = SurrogateModel.default()
    makers = {"los": lambda: LOSPolicy(model=model)}
    if a.mpc:
        makers["mpc"] = lambda: MPCPolicy(model)
    for p in a.policies:
        makers[str(p)] = load_policy_file(p).fresh
        if a.blind:
            makers[f"{p} (blind to s_left)"] = lambda p=p: Blind(load_policy_file(p))
    tasks = [(P, st) for es in a.eval_seeds for _, P, starts in eval_curves(es, 1, a.repeats, (0.05, 0.2), 0.3)
             for st in starts]
    print(f"{len(tasks)} runs each on the surrogate: evaluation seeds {a.eval_seeds}, {a.repeats} starts per curve")
    for name, make in makers.items():
        e_max, last, first, at_last = [], [], [], 0
        for r, (P, st) in enumerate(tasks):
            d = np.abs([s["d"] for s in run_episode(model, P, st, make(), run=r)["steps"]])
            e_max.append(d.max())
            last.append(d[-1])
            first.append(d[0])
            at_last += int(d[-1] == d.max() and d[-1] > d[0])
        added = np.maximum(np.array(e_max) - np.array(first), 0.0)
        print(f"{name}: e_max {np.mean(e_max):.4f} m; last pose |d| mean {np.mean(last):.4f} median "
              f"{np.median(last):.4f} m; e_max at the last pose in {at_last} of {len(tasks)} runs; e_max beyond "
              f"the start's |d| {np.mean(added):.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
