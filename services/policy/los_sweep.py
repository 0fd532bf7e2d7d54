"""The documented sweep that chose the LOS baseline's default gains.

Runs the ILOS policy over a grid of gains on a fixed, seeded set of curves (degrees 6, 8 and 10,
`--curves` of each, sweep seed 1000: disjoint from `koi up`'s default seed 0) on the surrogate of
Table 1, in process (`koi.services.loop`), and ranks the gains by mean e_bar over all runs, counting
a run that leaves the path as e_bar = R_E. Prints the table; `--json FILE` writes it.

    python -m koi.services.policy.los_sweep

Result on the shipped Table 1 (4 curves of each degree, 84 gain sets, 2026-12-13), best first
and a few others (score = mean e_bar with off-path runs counted as R_E; every run of every gain
set here reached the end):

    Delta     K sigma   score   e_bar   e_max   k_o  done
     0.10  1.50  0.00  0.0206  0.0206  0.0991  1.33  1.00   <- the default (LOSGains)
     0.10  1.25  0.00  0.0214  0.0214  0.0930  1.42  1.00
     0.10  1.00  0.00  0.0222  0.0222  0.1000  1.33  1.00
     0.15  2.00  0.00  0.0230  0.0230  0.1069  1.42  1.00
     0.05  0.50  0.00  0.0539  0.0539  0.1340  3.92  1.00   (look-ahead too short: chatter)
     0.50  0.50  0.00  0.0764  0.0764  0.1539  8.00  1.00
     1.00  0.50  0.00  0.1068  0.1068  0.1913 13.08  1.00   (too lazy: lags on bends)

The optimum is inside the grid in both Delta and K. The integral term (sigma = 0.2) made every
gain set worse on these short curves, so the default is plain LOS (sigma = 0); it stays
available for currents and biased fish.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np

from koi.services.guidance.curves import episode_curve
from koi.services.guidance.geometry import R_E
from koi.services.loop import run_episode
from koi.services.policy.los import LOSGains, LOSPolicy
from koi.services.sim.surrogate import SurrogateModel
from koi.services.helpfmt import HelpFormatter

GRID = {"Delta": (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0), "K": (0.5, 1.0, 1.25, 1.5, 2.0, 3.0), "sigma": (0.0, 0.2)}
SWEEP_SEED = 1000


def sweep(model: SurrogateModel, n_curves: int = 4, seed: int = SWEEP_SEED, grid=GRID) -> list[dict]:
    """One row per gain set: gains, mean e_bar (off-path runs count R_E), mean e_max, mean k_o,
    completion (share of runs that reached the end); sorted best first."""
    episodes = [episode_curve(f"bezier{deg}", seed, i) for deg in (6, 8, 10) for i in range(n_curves)]
    rows = []
    for Delta, K, sigma in itertools.product(grid["Delta"], grid["K"], grid["sigma"]):
        gains = LOSGains(Delta, K, sigma)
        recs = [run_episode(model, P, start, LOSPolicy(gains, model)) for P, start in episodes]
        rows.append({
            "Delta": Delta, "K": K, "sigma": sigma,
            "score": float(np.mean([r["e_bar"] if r["reached_end"] else R_E for r in recs])),
            "e_bar": float(np.mean([r["e_bar"] for r in recs])),
            "e_max": float(np.mean([r["e_max"] for r in recs])),
            "k_o": float(np.mean([r["k_o"] for r in recs])),
            "completion": float(np.mean([r["reached_end"] for r in recs])),
        })
    rows.sort(key=lambda r: r["score"])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="python -m koi.services.policy.los_sweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", help="surrogate table (default: the paper's Table 1)")
    ap.add_argument("--curves", type=int, default=4, help="curves of each degree (6, 8, 10)")
    ap.add_argument("--seed", type=int, default=SWEEP_SEED)
    ap.add_argument("--json", help="write the rows to this file")
    a = ap.parse_args(argv)
    model = SurrogateModel.load(a.model) if a.model else SurrogateModel.default()
    rows = sweep(model, a.curves, a.seed)
    print(f"{'Delta':>6} {'K':>5} {'sigma':>5} {'score':>7} {'e_bar':>7} {'e_max':>7} {'k_o':>5} {'done':>5}")
    for r in rows:
        print(f"{r['Delta']:6.2f} {r['K']:5.2f} {r['sigma']:5.2f} {r['score']:7.4f} {r['e_bar']:7.4f} "
              f"{r['e_max']:7.4f} {r['k_o']:5.2f} {r['completion']:5.2f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
