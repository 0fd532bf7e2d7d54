"""Benchmark of `koi train --recipe deploy` against the shipped LOS and the MPC reference.

Trains the recipe once per --train-seeds (or takes --policies already trained), then evaluates
every policy as the outside check does: `koi eval`'s curves (one of each degree 6, 10, 8 per
evaluation seed, --repeats starts each, 0.05-0.2 m to either side, heading within 0.3 rad) on
each --eval-seeds, on the surrogate and on the physics fish through the camera model. Prints per
training seed the recipe's wall time, its stop rule, its greedy line reward, and the e_bar /
e_max / k_o / completion of the policy, LOS and MPC; then over all (training seed x evaluation
seed) cells the ratio of mean e_bar to LOS's and the mean difference policy - LOS, with
bootstrap 95 % intervals (10,000 resamples of the cells).

    python bench/deploy_bench.py [--train-seeds 0 1 2 3 4] [--eval-seeds 100 101 102 103 104]
                                 [--policies DIR/policy.pt ...] [--no-physics] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from koi.services.policy.learn.evaluate import eval_curves, evaluate  # noqa: E402
from koi.services.policy.learned import load_policy_file  # noqa: E402
from koi.services.policy.los import LOSPolicy  # noqa: E402
from koi.services.policy.mpc import MPCPolicy  # noqa: E402
from koi.services.sim.engines import PHYSICS_DEFAULT  # noqa: E402
from koi.services.sim.fishmodel import FishModel  # noqa: E402
from koi.services.sim.surrogate import SurrogateModel  # noqa: E402


def bootstrap(x: np.ndarray, stat, n: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of stat over resamples of the rows of x."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), (n, len(x)))
    vals = np.array([stat(x[i]) for i in idx])
    return float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--eval-seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104])
    ap.add_argument("--policies", nargs="+", help="evaluate these policy.pt files instead of training")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-physics", action="store_true")
    ap.add_argument("--no-surrogate", action="store_true")
    ap.add_argument("--train-args", nargs=argparse.REMAINDER, default=[], help="more koi train flags")
    ap.add_argument("--out", help="folder for the trained policies and bench.json (default: a temporary one)")
    a = ap.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="koi-deploy-"))
    out.mkdir(parents=True, exist_ok=True)
    trained = []
    if a.policies:
        for p in a.policies:
            doc = json.loads((Path(p).parent / "train.json").read_text())
            trained.append((Path(p), doc))
    else:
        for s in a.train_seeds:
            d = out / f"train-{s}"
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "koi.services.cli", "train", "--recipe", "deploy", "--seed", str(s),
                                "--no-progress", "--out", str(d), *a.train_args], capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr, file=sys.stderr)
                return 1
            doc = json.loads((d / "train.json").read_text())
            doc["bench_wall_s"] = time.perf_counter() - t0
            trained.append((d / "policy.pt", doc))
    model = SurrogateModel.default()
    fish = None if a.no_physics else FishModel.default()
    engines = ([] if a.no_surrogate else [("surrogate", None, None)]) + (
        [] if fish is None else [("physics", fish, PHYSICS_DEFAULT)])
    cells = {e: [] for e, _, _ in engines}  # rows: [policy, los, mpc] e_bar; plus e_max, k_o, completion
    rows = []
    for path, doc in trained:
        pol = load_policy_file(path)
        per = {}
        for eng, fm, cam in engines:
            acc = {n: {m: [] for m in ("e_bar", "e_max", "k_o", "completion")} for n in ("policy", "los", "mpc")}
            for es in a.eval_seeds:
                curves = eval_curves(es, 1, a.repeats, (0.05, 0.2), 0.3)
                res = evaluate({"policy": pol.fresh, "los": lambda: LOSPolicy(model=model),
                                "mpc": lambda: MPCPolicy(model)}, model, curves, fm, cam, camera_seed=es)
                for n in acc:
                    for m in acc[n]:
                        acc[n][m].append(res["summary"][n][m])
                cells[eng].append([res["summary"][n]["e_bar"] for n in ("policy", "los", "mpc")])
            per[eng] = {n: {m: float(np.mean(v)) for m, v in ms.items()} for n, ms in acc.items()}
        tr = doc["train"]
        rows.append({"policy": str(path), "seed": tr["seed"], "wall_s": tr["wall_s"], "stopped_by": tr["stopped_by"],
                     "rounds": len(tr["rounds"]), "greedy_line": tr["greedy_eval"]["mean_reward"], "eval": per})
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"evaluation: seeds {a.eval_seeds}, curves of degree 6, 10, 8 each, {a.repeats} starts 0.05-0.2 m either "
          f"side, heading +-0.3 rad")
    for r in rows:
        print(f"train seed {r['seed']}: {r['wall_s']:.0f} s, {r['rounds']} rounds ({r['stopped_by']}), greedy line "
              f"reward {r['greedy_line']:.3f}")
        for eng, per in r["eval"].items():
            line = "  ".join(f"{n} {v['e_bar']:.4f}/{v['e_max']:.3f}/{v['k_o']:.1f}/{v['completion']:.0%}"
                             for n, v in per.items())
            print(f"  {eng:9s} e_bar/e_max/k_o/done: {line}")
    summary = {}
    for eng, c in cells.items():
        x = np.array(c)
        ratio = float(x[:, 0].mean() / x[:, 1].mean())
        lo, hi = bootstrap(x, lambda s: s[:, 0].mean() / s[:, 1].mean())
        diff = float((x[:, 0] - x[:, 1]).mean())
        dlo, dhi = bootstrap(x, lambda s: (s[:, 0] - s[:, 1]).mean())
        mratio = float(x[:, 2].mean() / x[:, 1].mean())
        summary[eng] = {"cells": len(x), "ratio": ratio, "ratio_ci": [lo, hi], "diff_m": diff, "diff_ci": [dlo, dhi],
                        "mpc_ratio": mratio, "policy_better_share": float(np.mean(x[:, 0] < x[:, 1]))}
        print(f"{eng}: {len(x)} cells; mean e_bar policy / LOS = {ratio:.3f} (95 % CI {lo:.3f}-{hi:.3f}); policy - LOS "
              f"= {diff * 1000:+.2f} mm ({dlo * 1000:+.2f} to {dhi * 1000:+.2f}); policy better in "
              f"{summary[eng]['policy_better_share']:.0%} of cells; MPC / LOS = {mratio:.3f}")
    (out / "bench.json").write_text(json.dumps({"rows": rows, "summary": summary, "cells": cells}, indent=1))
    print(f"outputs in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
