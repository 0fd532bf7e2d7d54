"""`koi experiment`: the paper's procedure of section 3.2 that builds a surrogate table from a fish.

For each of the M = 7 inputs, G_r = 5 runs of K_r = 23 steps from rest with that input held; then
G_C = 3 runs of K_C = 59 steps with inputs drawn at random (uniformly over the 7, seeded). All runs
of a kind go in one batch. The table is fitted from the poses at step boundaries and the actions
(`koi.services.sim.fit`), so `--from FILE.mcap` fits the same way to a recorded session (its runs from
rest, whatever their inputs).

Writes DIR/surrogate.json (the shipped default's format), DIR/table.txt (the fitted table beside
the paper's Table 1, V_max by the project's rule and the paper's), DIR/speed.png (measured speed
curves of the random-input runs with the fitted eq. 5) and DIR/experiment.json (the runs).

Engines: `surrogate` (a surrogate table, `--model FILE`) and `physics` (the physics fish of
`--fish-model FILE`, driven by the inputs X^m of `--model` or Table 1; its poses are the centre of
gravity and the head's heading at the step boundaries, the truth without camera noise).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from koi.services.sim.engines import add_engine_flags, load_engine
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.fit import Fit, Run, fit
from koi.services.sim.physics import PhysicsFish
from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import N_ACTIONS, ModelError, SurrogateModel, arc_pose, speed, step_increments
from koi.services.helpfmt import HelpFormatter

M, G_R, K_R, G_C, K_C = 7, 5, 23, 3, 59


def surrogate_runs(model: SurrogateModel, actions: np.ndarray) -> np.ndarray:
    """Poses [N, K+1, 3] of N fish from rest at the origin (heading +x) under actions [N, K]."""
    n, K = actions.shape
    x, y, yaw = np.zeros(n), np.zeros(n), np.zeros(n)
    out = np.zeros((n, K + 1, 3))
    for k in range(K):
        s, dyaw = step_increments(np.full(n, k), actions[:, k], model.D, model.A, model.ramp_base)
        x, y, yaw = arc_pose(x, y, yaw, s, dyaw, 1.0)
        yaw = wrap_angle(yaw)
        out[:, k + 1] = np.stack([x, y, yaw], axis=-1)
    return out


def physics_runs(fish_model: FishModel, X, actions: np.ndarray, amplitude=None, every_substep: bool = False,
                 delay=None) -> np.ndarray:
    """Poses [N, K+1, 3] of N physics fish from rest at the origin (heading +x) under actions
    [N, K] (indices into the inputs X, rad), all in one batch. amplitude: the CPG's amplitude
    target of each fish [N] (1 = full, as by default; a battery's drop d is 1 - d). delay: each
    fish's command delay [N] (s; default the model's effects.delay). every_substep: the poses
    after every integration substep dt instead, [N, K S + 1, 3] with S = h / dt substeps a step
    (index k S is step k's start)."""
    n, K = actions.shape
    fish = PhysicsFish(n, fish_model)
    if amplitude is not None:
        fish.amplitude = fish.amplitude * np.asarray(amplitude, dtype=np.float64)
    if delay is not None:
        fish.delay = np.asarray(delay, dtype=np.float64)
    h, dt = fish_model.cpg.h, fish_model.dt
    S = int(round(h / dt)) if every_substep else 1
    out = np.zeros((n, K * S + 1, 3))
    out[:, 0] = np.stack(fish.pose(), -1)
    for k in range(K):
        u = np.asarray(X)[actions[:, k]]
        for s in range(1, S):
            fish.advance(u, s * dt)
            out[:, k * S + s] = np.stack(fish.pose(), -1)
        fish.step(u)
        out[:, (k + 1) * S] = np.stack(fish.pose(), -1)
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def protocol_actions(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's two experiments' inputs (indices m - 1): the held runs [M G_R, K_R] (the same
    for every seed) and the seeded random runs [G_C, K_C]."""
    const = np.repeat(np.arange(M), G_R)[:, None] * np.ones((1, K_R), dtype=np.int64)
    return const, np.random.default_rng(seed).integers(0, N_ACTIONS, (G_C, K_C))


def protocol(run_batch, seed: int = 0) -> list[Run]:
    """The paper's two experiments on an engine: run_batch(actions [N, K]) -> poses [N, K+1, 3]."""
    return protocols(run_batch, [seed])[0]


def protocols(run_batch, seeds) -> list[list[Run]]:
    """The experiments for several seeds, in two batches: the held runs once (they do not depend
    on the seed) and every seed's random runs together (batched fish are independent)."""
    const, _ = protocol_actions()
    rand = [protocol_actions(s)[1] for s in seeds]
    held = [Run(p, a, "constant") for p, a in zip(run_batch(const), const)]
    poses = run_batch(np.concatenate(rand))
    return [held + [Run(p, a, "random") for p, a in zip(poses[i * G_C:(i + 1) * G_C], r)] for i, r in enumerate(rand)]


def runs_from_recording(path, fish: str | None = None) -> list[Run]:
    """Runs from rest in a recording (a path or an open Recording): the poses that start steps
    (k = 0, 1, ...) and the actions decided on them, per (fish, run), up to the first missing step."""
    from koi.services.record.mcapfile import Recording

    rec = path if isinstance(path, Recording) else Recording(path)
    poses: dict = {}
    actions: dict = {}
    for m in rec.messages(["**/pose", "**/action"]):
        try:
            msg = m.decode()
        except Exception:
            continue
        if fish and msg.fish != fish:
            continue
        if m.type == "pose" and msg.k is not None and msg.run is not None:
            poses.setdefault((msg.fish, msg.run), {})[msg.k] = (msg.x, msg.y, msg.yaw)
        elif m.type == "action":
            actions.setdefault((msg.fish, msg.run), {})[msg.k] = msg.m
    runs = []
    for key in sorted(poses):
        p, a = poses[key], actions.get(key, {})
        K = 0
        while K in a and K + 1 in p and 0 in p:
            K += 1
        if K:
            runs.append(Run(np.array([p[k] for k in range(K + 1)]), np.array([a[k] for k in range(K)])))
    return runs


def table_text(f: Fit, paper: SurrogateModel) -> str:
    m = f.model
    lines = ["fitted table beside the paper's Table 1 (t_a = 0 / t_a = 1); D in m per step, A in rad per step",
             f"{'m':>2} {'X (rad)':>8}  {'D fitted':>13} {'D paper':>13}  {'A fitted':>15} {'A paper':>13}  steps"]
    for i in range(N_ACTIONS):
        flag = "" if f.observed[i].all() else "  (not observed: paper's value kept)"
        lines.append(f"{i + 1:>2} {m.X[i]:>8.2f}  {m.D[i, 0]:>6.3f}/{m.D[i, 1]:<6.3f} {paper.D[i, 0]:>6.2f}/{paper.D[i, 1]:<6.2f}  "
                     f"{m.A[i, 0]:>7.3f}/{m.A[i, 1]:<7.3f} {paper.A[i, 0]:>6.2f}/{paper.A[i, 1]:<6.2f}  "
                     f"{f.counts[i, 0]}/{f.counts[i, 1]}{flag}")
    lines.append(f"ramp base b: {m.ramp_base:.4f} (paper 1.15); 90 % of V_max after {np.log(10) / np.log(m.ramp_base):.1f} steps")
    lines.append(f"V_max: {m.V_max:.3f} m/s by the project's rule (mean D~ / h)" +
                 (f", {f.V_max_paper:.3f} m/s by the paper's (mean of the random runs' largest speed)" if f.V_max_paper else "") +
                 "; paper 0.3")
    lines.append(f"rms residual of the arc fit: {f.residual * 1000:.3f} mm")
    return "\n".join(lines)


def speed_plot(runs: list[Run], f: Fit, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rand = [r for r in runs if r.kind == "random"] or runs
    fig, ax = plt.subplots(figsize=(9, 4), dpi=100)
    curves = []
    for i, r in enumerate(rand):
        v = np.hypot(*np.diff(np.asarray(r.poses)[:, :2], axis=0).T) / f.model.h
        curves.append(v)
        ax.plot(np.arange(1, len(v) + 1), v, ".-", lw=0.8, ms=3, alpha=0.6, label="measured runs" if i == 0 else None)
    n = min(len(c) for c in curves)
    ax.plot(np.arange(1, n + 1), np.mean([c[:n] for c in curves], axis=0), "k-", lw=1.5, label="mean")
    k = np.arange(0, n + 1)
    ax.plot(k, speed(k, f.model.V_max, f.model.ramp_base), "r--", lw=1.5,
            label=f"eq. 5: V_max {f.model.V_max:.3f} m/s, b {f.model.ramp_base:.3f}")
    ax.set_xlabel("step k")
    ax.set_ylabel("speed |p(k) - p(k-1)| / h (m/s)")
    ax.set_title("speed ramp of the random-input runs and the fitted eq. 5")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi experiment", description=__doc__.split("\n\n")[0])
    add_engine_flags(ap, camera=False)
    ap.add_argument("--from", dest="from_file", metavar="FILE.mcap", help="fit to a recorded session instead of running")
    ap.add_argument("--fish", help="with --from: only this fish")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random inputs (default 0)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default runs/experiment-<time>)")
    return ap


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    paper = SurrogateModel.default()
    try:
        model, fish_model = load_engine(a)
    except (ModelError, FishModelError) as exc:
        ap.exit(2, f"koi experiment: error: {exc}\n")
    if a.from_file:
        from koi.services.record.mcapfile import open_recording

        runs = runs_from_recording(open_recording(a.from_file, "experiment"), a.fish)
        source = f"fitted to the recording {Path(a.from_file).name}"
    elif a.engine == "physics":
        runs = protocol(lambda acts: physics_runs(fish_model, model.X, acts), a.seed)
        source = f"fitted by koi experiment on the physics engine ({fish_model.name}, {fish_model.source})"
    else:
        runs = protocol(lambda acts: surrogate_runs(model, acts), a.seed)
        source = f"fitted by koi experiment on the surrogate engine ({model.source or a.model})"
    if not runs:
        ap.exit(2, "koi experiment: error: no runs from rest with poses and actions to fit\n")
    result = fit(runs, model.h, paper, source)
    out = Path(a.out or f"runs/experiment-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "surrogate.json").write_text(json.dumps(result.model.to_dict(), indent=1))
    text = table_text(result, paper)
    (out / "table.txt").write_text(text + "\n")
    speed_plot(runs, result, out / "speed.png")
    (out / "experiment.json").write_text(json.dumps({
        "engine": "recording" if a.from_file else a.engine, "seed": a.seed,
        "runs": [{"kind": r.kind, "poses": np.asarray(r.poses).tolist(), "actions": np.asarray(r.actions).tolist()} for r in runs],
    }))
    print(text)
    print(f"outputs in {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
