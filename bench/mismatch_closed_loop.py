"""The closed loop of `koi mismatch`: does a policy trained on the corrected model swim better on
the fish that has the effect than one trained on the uncorrected table?

For each seed: a 20-run session (LOS, the lab's layout) is generated on the surrogate with a
concealed effect (default: an actuator bias of 0.05 rad per step and a current of 2.5 cm/s);
`koi mismatch` turns it into corrected.json; two policies are trained the same way, one with
`--model` Table 1 (uncorrected) and one with `--model corrected.json`: by default with
`koi train --recipe deploy --physics-rounds 0` (each to its own stop rule; its MPC teacher plans with
the model it is given, effects included; no rounds on the physics fish, which is not this truth),
or with `--trainer a2c` by A2C on Bezier curves for `--train-seconds`;
both are evaluated by `koi eval` (Table 2: curves of degree 6, 10, 8, 5 starts each) on the truth
(Table 1 with the effect on). Prints Table 2 side by side per seed and the mean e_bar ratio.

    python bench/mismatch_closed_loop.py --seeds 0 1 2 [--trainer deploy|a2c] [--train-seconds 240]
        [--out runs/mismatch-closed-loop]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

TRUTH = {"actuator_bias": {"rad_per_step": 0.05}, "current": {"vx": 0.0, "vy": 0.025}}


def koi(*args, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "koi.services.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, check=True, **kw)


def learned(summary: dict) -> dict:
    """The learned policy's row of a koi eval summary (the one that is neither LOS nor the MPC)."""
    return next(v for k, v in summary.items() if k not in ("los", "mpc"))


def side_by_side(rows: list[dict]) -> str:
    lines = ["| seed | effects found | uncorrected policy e_bar / e_max / k_o (m, m, steps) | corrected policy | LOS | MPC (truth) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        u, c = learned(r["uncorrected"]), learned(r["corrected"])
        lines.append(f"| {r['seed']} | {', '.join(r['found'])} | {u['e_bar']:.3f} / {u['e_max']:.3f} / {u['k_o']:.1f} | "
                     f"{c['e_bar']:.3f} / {c['e_max']:.3f} / {c['k_o']:.1f} | {r['uncorrected']['los']['e_bar']:.3f} | "
                     f"{r['uncorrected'].get('mpc', {}).get('e_bar', float('nan')):.3f} |")
    ratio = [learned(r["corrected"])["e_bar"] / learned(r["uncorrected"])["e_bar"] for r in rows]
    lines.append(f"\ne_bar corrected / uncorrected: mean {np.mean(ratio):.2f} (per seed {', '.join(f'{x:.2f}' for x in ratio)})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--trainer", choices=("deploy", "a2c"), default="deploy",
                    help="deploy: koi train --recipe deploy (its own stop rule); a2c: A2C on Bezier curves")
    ap.add_argument("--train-seconds", type=float, default=240.0, help="--trainer a2c: wall time per policy, s")
    ap.add_argument("--truth", default=json.dumps(TRUTH), help="the concealed effects block (JSON)")
    ap.add_argument("--out", default="runs/mismatch-closed-loop")
    ap.add_argument("--table", metavar="closed_loop.json", help="only print the table of an earlier run")
    a = ap.parse_args(argv)
    if a.table:
        print(side_by_side(json.loads(Path(a.table).read_text())))
        return 0
    from koi.services.mismatch.sessions import SessionSpec, generate
    from koi.services.sim.surrogate import SurrogateModel

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    table = SurrogateModel.default()
    truth = table.with_effects(json.loads(a.truth))
    truth_file = out / "truth.json"
    truth_file.write_text(json.dumps(truth.to_dict(), indent=1))
    rows = []
    for seed in a.seeds:
        d = out / f"seed{seed}"
        d.mkdir(exist_ok=True)
        generate(SessionSpec(runs=20, seed=1000 + seed, model=truth), d / "session.mcap")
        koi("mismatch", d / "session.mcap", "--out", d / "mismatch", "--no-report")
        found = json.loads((d / "mismatch" / "mismatch.json").read_text())
        corrected = found["corrected_model"]
        procs = {}
        for label, model in (("uncorrected", None), ("corrected", corrected)):
            args = [sys.executable, "-m", "koi.services.cli", "train", "--seed", str(seed), "--no-progress",
                    "--out", str(d / label)]
            if a.trainer == "deploy":
                args += ["--recipe", "deploy", "--physics-rounds", "0"]  # the truth here is the surrogate's
            else:
                args += ["--curve", "bezier", "--max-seconds", str(a.train_seconds), "--threshold", "1"]
            if model:
                args += ["--model", model]
            procs[label] = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                            env=dict(os.environ, OMP_NUM_THREADS="1"))
        for label, p in procs.items():
            if p.wait() != 0:
                raise SystemExit(f"koi train ({label}) failed: {p.stderr.read().decode()[-2000:]}")
        res = {}
        for label in ("uncorrected", "corrected"):
            r = koi("eval", d / label / "policy.pt", "--model", truth_file, "--seed", 100 + seed, "--json",
                    "--out", d / f"eval-{label}")
            res[label] = json.loads(r.stdout)["summary"]
        rows.append({"seed": seed, "found": [e["name"] for e in found["effects"]], **res})
        print(json.dumps(rows[-1]), flush=True)
    (out / "closed_loop.json").write_text(json.dumps(rows, indent=1))
    print(side_by_side(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
