"""`koi eval POLICY`: the paper's evaluation (section 4.2, Table 2) of a policy beside the LOS baseline.

The policy (trained on the line) follows seeded random Bezier curves of degree 6, 10 and 8
(`--curves` of each, default 1 as in the paper), `--repeats` runs each (default 5) from seeded
starts near the curve's start (`--start-offset`, `--start-heading` widen them); the LOS baseline
and the MPC reference (`koi.services.policy.mpc`) run the same curves from the same starts. For
each curve it reports e_bar, e_max and k_o averaged over the runs (as Table 2) and the completion
(share of runs that reached the end), and draws a PNG with both policies' tracks.

The runs use the in-process loop (`koi.services.loop`): the same cores as the services. POLICY is a
policy.pt, a policy.onnx, `los` or `mpc`.

`--engine physics` deploys on the physics fish (`--fish-model FILE`, default the shipped one),
seen through the camera model (`--camera-*`, as `koi sim`), all runs of a curve in one batch:
the paper's sim-to-real step. The LOS baseline's actuator model is the surrogate table
(`--model`, default Table 1), as is the policy's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from koi.services.guidance.curves import CurveError, random_curve, start_near
from koi.services.loop import run_episode, run_episodes_physics
from koi.services.policy.learned import PolicyLoadError, load_policy_file
from koi.services.policy.los import LOSPolicy
from koi.services.policy.mpc import MPCConfig, MPCPolicy
from koi.services.sim.fishmodel import FishModelError
from koi.services.sim.engines import add_engine_flags, camera_spec, load_engine
from koi.services.sim.surrogate import ModelError, SurrogateModel
from koi.services.helpfmt import HelpFormatter

DEGREES = (6, 10, 8)
"""The paper's curves P1, P2, P3."""


def eval_curves(seed: int, n_curves: int, repeats: int, offset=None, heading: float | None = None):
    """[(label, control points, [starts])] for the evaluation, all from `seed`.

    offset: (lo, hi) m, starts that far from the curve's start point on either side (default: the
    paper-like 0.02-0.15 m on the right); heading: starts within +-heading rad of the tangent
    (default +-pi/8)."""
    out = []
    kw = {}
    if offset is not None:
        kw.update(offset=tuple(offset), either_side=True)
    if heading is not None:
        kw.update(heading=(-heading, heading))
    for j, deg in enumerate(DEGREES):
        for i in range(n_curves):
            rng = np.random.default_rng([seed, deg, i])
            P = random_curve(rng, deg)
            starts = [start_near(np.random.default_rng([seed, deg, i, r]), P, **kw) for r in range(repeats)]
            label = f"P{j + 1}" if n_curves == 1 else f"P{j + 1}.{i + 1}"
            out.append((label, P, starts))
    return out


def evaluate(policies: dict, model: SurrogateModel, curves, fish_model=None, camera=None, camera_seed: int = 0) -> dict:
    """{"curves": [{label, degree, control_points, <policy>: {e_bar, e_max, k_o, completion, runs}}], "summary"}

    On the surrogate `model`, or with `fish_model` on the physics fish through `camera` (a
    CameraSpec or None)."""
    rows = []
    for ci, (label, P, starts) in enumerate(curves):
        row = {"label": label, "degree": len(P) - 1, "control_points": P.tolist()}
        batch = {}
        if fish_model is not None:
            tasks = [(P, st, make()) for make in policies.values() for st in starts]
            recs_all = run_episodes_physics(fish_model, model, tasks, camera, camera_seed + ci)
            for j, name in enumerate(policies):
                batch[name] = recs_all[j * len(starts):(j + 1) * len(starts)]
        for name, make in policies.items():
            recs = batch.get(name) or [run_episode(model, P, st, make(), run=r) for r, st in enumerate(starts)]
            row[name] = {
                "e_bar": float(np.mean([r["e_bar"] for r in recs])), "e_max": float(np.mean([r["e_max"] for r in recs])),
                "k_o": float(np.mean([r["k_o"] for r in recs])), "completion": float(np.mean([r["reached_end"] for r in recs])),
                "runs": [{"start": r["start"], "e_bar": r["e_bar"], "e_max": r["e_max"], "k_o": r["k_o"],
                          "reason": r["reason"], "track": [[s["x"], s["y"]] for s in r["steps"]]} for r in recs],
            }
        rows.append(row)
    summary = {name: {m: float(np.mean([r[name][m] for r in rows])) for m in ("e_bar", "e_max", "k_o", "completion")}
               for name in policies}
    return {"curves": rows, "summary": summary}


def table(result: dict, names: list[str]) -> str:
    head = f"{'curve':<7} {'deg':>3}  " + "  ".join(f"{n + ': e_bar / e_max (m) / k_o':<30} {'done':>5}" for n in names)
    lines = ["e_bar, e_max: mean and largest distance to the path, m; k_o: steps outside R* = 0.1 m; done: share "
             "of the runs that reached the end", head]
    for r in result["curves"]:
        cells = []
        for n in names:
            s = r[n]
            cells.append(f"{s['e_bar']:.3f} / {s['e_max']:.3f} / {s['k_o']:<5.1f}{'':<11} {s['completion']:>5.0%}")
        lines.append(f"{r['label']:<7} {r['degree']:>3}  " + "  ".join(cells))
    cells = []
    for n in names:
        s = result["summary"][n]
        cells.append(f"{s['e_bar']:.3f} / {s['e_max']:.3f} / {s['k_o']:<5.1f}{'':<11} {s['completion']:>5.0%}")
    lines.append(f"{'mean':<7} {'':>3}  " + "  ".join(cells))
    lines.append("(the paper's real robot: P1 0.062/0.199/2.4, P2 0.038/0.173/10.8, P3 0.051/0.212/22)")
    return "\n".join(lines)


def plot(result: dict, names: list[str], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from koi.services.up.plots import draw_tank

    colors = ["tab:red", "tab:green", "tab:purple", "tab:orange"]
    for r in result["curves"]:
        fig, ax = plt.subplots(figsize=(9.5, 5.0), dpi=100)
        tracks, starts = [], []
        for c, n in zip(colors, names):
            for i, run in enumerate(r[n]["runs"]):
                t = np.asarray(run["track"])
                tracks.append((t[:, 0], t[:, 1], f"{n}: e_bar {r[n]['e_bar']:.3f} m" if i == 0 else None, c))
                if c == colors[0]:  # the starts are the same for every policy
                    st = run["start"]
                    starts.append((st["x"], st["y"], st["yaw"]))
        draw_tank(ax, r["control_points"], tracks, starts, path_label=f"desired {r['label']} (degree {r['degree']})")
        ax.set_title(f"curve {r['label']} (degree {r['degree']}): {len(r[names[0]]['runs'])} runs per policy")
        fig.tight_layout()
        fig.savefig(out_dir / f"{r['label']}.png")
        plt.close(fig)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", metavar="POLICY", help="policy.pt, policy.onnx, los or mpc; LOS and the MPC reference "
                    "always run beside it")
    ap.add_argument("--repeats", type=int, default=5, help="runs per curve (default 5)")
    ap.add_argument("--curves", type=int, default=1, help="curves of each degree (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the curves and starts (default 0)")
    ap.add_argument("--start-offset", type=float, nargs=2, metavar=("LO", "HI"),
                    help="start LO..HI m from the curve's start point, on either side (default: 0.02..0.15 m on its "
                         "right)")
    ap.add_argument("--start-heading", type=float, metavar="RAD",
                    help="start heading within +-RAD of the curve's tangent (default: pi/8)")
    ap.add_argument("--mpc-horizon", type=int, default=MPCConfig().horizon,
                    help=f"look-ahead of the MPC reference, steps (default {MPCConfig().horizon})")
    add_engine_flags(ap)
    ap.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    ap.add_argument("--out", metavar="DIR", help="folder for eval.json and the PNGs (default runs/eval-<time>)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.curves < 1:
        ap.error("--repeats and --curves must be at least 1")
    if a.start_offset is not None and not (0 <= a.start_offset[0] <= a.start_offset[1] < 0.6):
        ap.error("--start-offset needs 0 <= LO <= HI < 0.6 m (R_E = 0.643 m ends a run)")
    if a.start_heading is not None and not 0 <= a.start_heading <= math.pi / 2:
        ap.error("--start-heading must be in [0, pi/2] rad")
    if not 1 <= a.mpc_horizon <= 4:
        ap.error("--mpc-horizon must be 1..4")
    try:
        model, fish_model = load_engine(a)
        camera = camera_spec(a)
    except (ModelError, FishModelError) as exc:
        ap.exit(2, f"koi eval: error: {exc}\n")
    policies = {}
    if a.policy not in ("los", "mpc"):
        try:
            learned = load_policy_file(a.policy)
        except PolicyLoadError as exc:
            ap.exit(2, f"koi eval: error: {exc}\n")
        policies[learned.name] = learned.fresh  # a policy per run: one that sees its last action keeps it
    policies["los"] = lambda: LOSPolicy(model=model)
    policies["mpc"] = lambda: MPCPolicy(model, MPCConfig(horizon=a.mpc_horizon))
    if a.policy == "mpc":
        policies = {"mpc": policies["mpc"], "los": policies["los"]}
    try:
        curves = eval_curves(a.seed, a.curves, a.repeats, a.start_offset, a.start_heading)
    except CurveError as exc:
        ap.exit(2, f"koi eval: error: {exc}\n")
    result = evaluate(policies, model, curves, fish_model, camera, a.camera_seed)
    result["config"] = {"policy": a.policy, "repeats": a.repeats, "curves": a.curves, "seed": a.seed,
                        "start_offset": a.start_offset, "start_heading": a.start_heading, "mpc_horizon": a.mpc_horizon,
                        "model": a.model or "embedded", "engine": a.engine,
                        "fish_model": (a.fish_model or "embedded") if fish_model else None,
                        "camera": camera.__dict__ if camera else None}
    out = Path(a.out or f"runs/eval-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result, indent=1))
    names = list(policies)
    plot(result, names, out)
    if a.json:
        print(json.dumps({k: v for k, v in result.items()}, indent=1))
    else:
        print(table(result, names))
        print(f"outputs in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
