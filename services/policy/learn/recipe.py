"""`koi train --recipe deploy`: the project's recipe for a policy to deploy.

Why each choice (the figures are in the README and on the learning issue):
- Imitate the MPC reference by DAgger (`dagger.py`) instead of maximising the reward by trial:
  the reward of eq. 9 separates a 2 cm from a 2.6 cm mean error by 0.01 per step, a signal PPO
  and A2C need millions of episodes to resolve, while the teacher's choice is a label on every
  state. The teacher looks `teacher_horizon` steps ahead with the exact surrogate table.
- Curves and the line: 3/4 of the fish follow the curve generator's paths (degrees 6, 8, 10;
  a pool of 256 drawn from the training seed, a stream disjoint from `koi eval`'s), 1/4 the
  training line, so the policy that tracks curves also keeps the paper's line bar (0.94).
- Starts wider than the evaluation's: on curves 0.35 m to either side and heading within pi/4
  (`koi eval --start-offset 0.05 0.2 --start-heading 0.3` is inside that), on the line 0.6 m to
  either side.
- Observation noise like the camera's (3 mm, 0.02 rad: v 0.01 m/s, d 3 mm, alpha and beta 0.02
  rad) on what the student sees; the teacher labels the true state.
- Randomised tables (D by +-20 %, A by +-0.05 rad per entry and fish), with a privileged teacher
  that plans with each fish's own table: the fish the student rides is never exactly the nominal
  model, as the physics fish and the robot are not. A per-fish drift (`--randomize-bias`) and a
  per-fish split of the beat's turn between its halves (`--randomize-split`) are available but
  off: with them the student did worse, not better, on the physics fish (README).
- A recoil drawn per fish is there but off (`recoil`, `--recoil LO HI`: uniform in [LO, HI] per
  fish, `yaw_inertia` with carry -r, a step turning (1 + r) x its table entry and giving back r of
  the previous step's turn, so a held input still turns its entry; the privileged teacher knows
  each fish's). Table 1 was measured with held inputs, which hide how a body that has just turned
  swings back: the physics fish under random inputs turns about twice its table entry and gives
  back 0.84 of the previous one's (least squares; carry -0.40 fitted on its measured turns), and
  `koi mismatch` on its sessions finds each step's heading falling against the previous step's
  command. With `--recoil 0 0.4` the student followed the physics fish at 1.026 x LOS's e_bar
  instead of 1.174, the surrogate at 0.892 instead of 0.864 (bench/deploy_bench.py, README): off
  while it spends most of the surrogate's margin and still does not beat LOS on the physics fish.
- A speed factor per fish on its whole table (`randomize_speed`, `--randomize-speed LO HI`, off:
  1 1): the physics fish swims 1.2 x Table 1's speed (`koi mismatch`), and a student that never
  saw so fast a fish reads its v outside what it learned. With `--randomize-speed 1.0 1.4
  --recoil 0 0.4` the student followed the physics fish at 1.015 x LOS (recoil alone 1.026), the
  surrogate at 0.894: it now swims the physics fish as its teacher does (the MPC: 1.019), so what
  is left is the teacher's (README, "Measured").
- Network: two hidden layers of 64 (tanh); the ONNX input `obs` [batch, 5], and the action its fish
  swam in the previous step (`last_action`, `--last-action on|off`, on: a second ONNX input
  `m_prev` with an initializer default, kept per run by the policy service), which tells the
  student something of the body's state that the oracle below decides from; and the change of its
  observation since the previous step (`last_obs`, `--last-obs on|off`, on: a third ONNX input
  `obs_delta`, default zeros), which shows how fast the heading and distance are changing: with
  it the student follows the physics fish at 0.939 x LOS (95 % 0.907-0.971) instead of 0.968
  (0.932-1.007), the surrogate at 0.848 instead of 0.864. And the arc length from its projection
  to the path's end (`see_end`, `--see-end on|off`, on: a fourth ONNX input `s_left`, default
  far; guidance sends it in each obs): s_k holds no distance along the path, so without it the
  student cannot plan where its last stride lands, the pose whose distance to the end point is
  the run's last |d| and often its e_max; its teacher, which sees the path, does.
- Physics rounds (`physics_rounds` 3, `--physics-rounds N`): after the stop rule, N more
  student-driven rounds with `physics_envs` (96) physics fish (the torch port, `--fish-model`)
  beside the surrogate's. Their states are labelled by `physics_teacher` (`--physics-teacher`):
  `oracle`, the oracle planner (`koi.services.policy.oracle`: the MPC's cost with the physics fish
  itself as the model, `ORACLE_HORIZON` step ahead from its whole state; it follows the physics
  fish at 0.52 x LOS, the table's MPC at 1.0), or `table`, the MPC planning with Table 1 from the
  physics fish's true pose. The student still sees only its observation (and the two inputs
  above). With them the student follows the physics fish at 0.968 x LOS's e_bar instead of 1.174
  (0.939 with `last_obs`), the surrogate at 0.864 as before; training takes 350-430 s instead of
  about 100 (bench/deploy_bench.py, README). A policy
  for another robot (`--model` a table of its own) should pass `--physics-rounds 0` or its own
  `--fish-model`: the shipped physics fish is calibrated against Table 1. `physics_share`
  (`--physics-share P`, default none: every label alike) draws P of each minibatch from the
  physics fish's labels (0.3 did no better).
Explicit flags override the recipe (`--envs`, `--hidden`, `--lr`, `--obs-noise`, `--randomize-D`,
`--randomize-A`, `--randomize-speed`, `--d0`, `--alpha0`, `--curve`, `--max-seconds`,
`--teacher-horizon`, `--recoil`, `--last-action`, `--last-obs`, `--see-end`, `--physics-rounds`, `--physics-envs`,
`--physics-teacher`, `--physics-share`, ...);
train.json records the recipe and what was overridden. SIGINT or SIGTERM ends the round in
progress and writes the policy so far (train.json: `"complete": false`; exit status 128 + signal).
"""

from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

from koi.services.policy.learn.a2c import greedy_eval
from koi.services.policy.learn.dagger import Dagger, DaggerConfig
from koi.services.policy.learn.env import EnvConfig, FishEnv
from koi.services.policy.learn.nets import PolicyNet, make_checkpoint
from koi.services.policy.mpc import MPCConfig

RECIPES = ("deploy",)
ORACLE_HORIZON = 1
"""The look-ahead of the physics rounds' oracle teacher (`--physics-teacher oracle`), steps: 7 planning
physics fish per fish and label (49 for 2 steps would cost 7 x as much)."""
DEPLOY = {
    "envs": 512,
    "line_share": 0.25,
    "curve": "bezier",
    "n_curves": 256,
    "d0": [-0.35, 0.35],
    "line_d0": [-0.6, 0.6],
    "alpha0": [-math.pi / 4, math.pi / 4],
    "obs_noise": [0.01, 0.003, 0.02, 0.02],
    "randomize_D": 0.2,
    "randomize_A": 0.05,
    "randomize_bias": 0.0,
    "randomize_split": 0.0,
    "randomize_speed": [1.0, 1.0],
    "hidden": [64, 64],
    "lr": 3e-3,
    "teacher_horizon": 3,
    "recoil": [0.0, 0.0],
    "last_action": True,
    "last_obs": True,
    "see_end": True,
    "physics_rounds": 3,
    "physics_envs": 96,
    "physics_teacher": "oracle",
    "physics_share": None,
    "max_seconds": 600.0,
}
"""The deploy recipe's settings (see the module docstring for why)."""

OVERRIDABLE = {"envs": "envs", "curve": "curve", "d0": "d0", "alpha0": "alpha0", "obs_noise": "obs_noise",
               "randomize_D": "randomize_D", "randomize_A": "randomize_A", "randomize_bias": "randomize_bias",
               "randomize_split": "randomize_split", "randomize_speed": "randomize_speed", "hidden": "hidden", "lr": "lr",
               "teacher_horizon": "teacher_horizon", "recoil": "recoil", "last_action": "last_action",
               "last_obs": "last_obs", "see_end": "see_end",
               "physics_rounds": "physics_rounds", "physics_envs": "physics_envs",
               "physics_teacher": "physics_teacher", "physics_share": "physics_share", "max_seconds": "max_seconds"}
"""Recipe setting -> the koi train flag (argparse dest) that overrides it."""
NOT_APPLICABLE = ("algo", "rollout", "minibatches", "entropy", "gamma", "compile", "resume", "window", "threshold",
                  "max_episodes", "engine")
"""Flags of the RL protocols that mean nothing to the deploy recipe: given with it, they are an error."""


def settings(explicit: dict) -> tuple[dict, list[str]]:
    """The recipe with the explicitly given flags applied, and the names overridden."""
    rec = dict(DEPLOY)
    over = []
    for key, dest in OVERRIDABLE.items():
        if dest in explicit:
            rec[key] = explicit[dest]
            over.append(key)
    return rec, over


def run(a, explicit: dict, model, out: Path, log=print, fish_model=None) -> dict:
    """Train by the deploy recipe into `out`; returns the train.json document. fish_model: the
    physics fish of the physics rounds (default the shipped one)."""
    from koi.services.policy.learn.train import _cpu_copy, write_outputs

    rec, over = settings(explicit)
    for key in ("last_action", "last_obs", "see_end"):
        if isinstance(rec[key], str):  # the flag's on / off
            rec[key] = rec[key] == "on"
    torch.manual_seed(a.seed)
    n_line = max(1, round(rec["envs"] * rec["line_share"])) if rec["line_share"] > 0 else 0
    n_curve = max(1, rec["envs"] - n_line)
    common = dict(obs_noise=tuple(rec["obs_noise"]), randomize_D=rec["randomize_D"], randomize_A=rec["randomize_A"],
                  randomize_bias=rec["randomize_bias"], randomize_split=rec["randomize_split"],
                  randomize_speed=tuple(rec["randomize_speed"]), randomize_recoil=tuple(rec["recoil"]), device=a.device,
                  model=model, alpha0=tuple(rec["alpha0"]),
                  # torch's step, on which the recipe's figures (README) were measured: numpy's
                  # (`NumpyCore`, an eager CPU env's default) differs in float32's last bits
                  core="torch")
    curve_cfg = EnvConfig(n_envs=n_curve, curve=rec["curve"], curve_d0=tuple(rec["d0"]), n_curves=rec["n_curves"],
                          seed=a.seed * 1000, **common)
    pool = FishEnv._curve_pool(curve_cfg)  # the training curves (the physics rounds swim them too)
    envs = [FishEnv(curve_cfg, paths=pool)]
    if n_line:
        envs.append(FishEnv(EnvConfig(n_envs=n_line, curve="line", d0=tuple(rec["line_d0"]), seed=a.seed * 1000 + 1,
                                      **common)))
    actor = PolicyNet(tuple(rec["hidden"]), last_action=rec["last_action"], last_obs=rec["last_obs"],
                      see_end=rec["see_end"]).to(a.device)
    cfg = DaggerConfig(horizon=rec["teacher_horizon"], lr=rec["lr"], physics_share=rec["physics_share"])
    mpc = MPCConfig(horizon=cfg.horizon)
    oracle = MPCConfig(horizon=ORACLE_HORIZON) if rec["physics_teacher"] == "oracle" else None
    trainer = Dagger(actor, cfg, mpc, a.seed, oracle)

    def progress(row):
        if not a.no_progress:
            rets = " ".join(f"{x:.4f}" for x in row["returns"])
            where = "curves, line, physics fish" if len(row["returns"]) > len(envs) else "curves, line"
            print(f"round {row['round']} ({row['driver']} drives): mean episode reward {rets} ({where}); "
                  f"agreement with the teacher {row['agreement']:.3f}; {row['labels']} labels; {row['wall_s']:.0f} s",
                  file=sys.stderr, flush=True)

    asked: list[int] = []  # SIGINT/SIGTERM: finish the round, then write what there is

    def on_signal(signum, _frame):
        if asked:
            raise KeyboardInterrupt
        asked.append(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    t0 = time.perf_counter()
    figures = trainer.train(envs, rec["max_seconds"], progress, lambda: bool(asked))
    physics, swum = None, list(envs)
    if rec["physics_rounds"] > 0 and figures["stopped_by"] in ("converged", "max_rounds"):
        swum.append(_physics_env(rec, a, model, fish_model, common, pool))
        physics = trainer.fine_tune(swum, rec["physics_rounds"],
                                    rec["max_seconds"] - (time.perf_counter() - t0), progress, lambda: bool(asked))
        if physics["stopped_by"] != "rounds":
            figures["stopped_by"] = physics["stopped_by"]
    wall = time.perf_counter() - t0
    actor_cpu = _cpu_copy(actor)
    greedy = greedy_eval(actor_cpu, FishEnv(EnvConfig(n_envs=a.eval_episodes, curve="line", seed=a.seed + 10007,
                                                      model=model, core="torch")))
    complete = figures["stopped_by"] != "interrupted"
    train = {"complete": complete, "recipe": "deploy", "stopped_by": figures["stopped_by"],
             "reached_stop_rule": figures["stopped_by"] in ("converged", "max_rounds"),
             "rounds": figures["rounds"], "physics_rounds": physics["rounds"] if physics else [],
             "episodes": trainer.episodes,
             "env_steps": sum(e.total_steps for e in swum), "wall_s": wall,
             "greedy_eval": {"episodes": a.eval_episodes, "mean_reward": greedy, "bar": 0.94},
             "seed": a.seed}
    cfg_doc = {"recipe": "deploy", "settings": rec, "overridden": over, "dagger": asdict(cfg), "mpc": asdict(mpc),
               "oracle": asdict(oracle) if oracle else None,
               "seed": a.seed, "device": a.device, "model": a.model or "embedded"}
    ck = make_checkpoint(actor_cpu, "dagger", model.X, model.to_dict(), cfg_doc, train, None, trainer.optimizer)
    doc = write_outputs(out, ck, actor_cpu, trainer.history, 50, a.threshold,
                  f"deploy recipe (DAgger from the MPC): {len(figures['rounds'])} rounds, {wall:.0f} s",
                  {"env": [{k: v for k, v in asdict(e.cfg).items() if k != "model"} for e in envs]}, model)
    more = f" and {len(physics['rounds'])} on the physics fish" if physics else ""
    log(f"deploy recipe: {figures['stopped_by']} after {len(figures['rounds'])} rounds{more}, {trainer.episodes} episodes, "
        f"{wall:.1f} s; greedy line reward {greedy:.3f} over {a.eval_episodes} fresh episodes (bar 0.94); "
        f"version {ck['version']}; outputs in {out}/")
    doc["signal"] = asked[0] if asked else None
    return doc


def _physics_env(rec: dict, a, model, fish_model, common: dict, pool: list):
    """The physics fish's environment of the physics rounds: on the recipe's curve pool (the
    training seed's), with its starts and camera-like noise; no randomised tables (its motion is
    the body's, and the teacher plans with the nominal one)."""
    from koi.services.policy.learn.env import PhysicsFishEnv
    from koi.services.sim.fishmodel import FishModel

    cfg = EnvConfig(n_envs=rec["physics_envs"], curve=rec["curve"], curve_d0=tuple(rec["d0"]), n_curves=rec["n_curves"],
                    seed=a.seed * 1000 + 2, obs_noise=common["obs_noise"], device=a.device, model=model,
                    alpha0=common["alpha0"])
    return PhysicsFishEnv(cfg, fish_model or FishModel.default(), paths=pool)
