"""`koi train`: the paper's training protocol on the batched surrogate, with A2C or PPO.

Defaults follow section 3.6 and NOTES.md: a straight line in open water, starts on its right with
d(0) ~ U(0, R_E) and alpha(0) ~ U(-pi/4, pi/4), k_max = 100, and training stops when the mean
reward of the last 50 finished episodes reaches 0.94 (`--threshold`). Because a lucky window can
cross the bar, train.json also reports the greedy policy's mean episode reward over 1000 fresh
line episodes.

Writes to --out: policy.pt (the checkpoint, see nets.py), policy.onnx, train.json,
learning_curve.png and tb/ (TensorBoard: losses, entropy, KL (PPO) and the learning rate under
`loss/`, `policy/` and `train/`, and the stop rule's window mean under `reward/`, every iteration
and once more at the end). `--publish` sends the trained policy to the policy services serving
`--name` over Zenoh.

Interrupted training keeps its work: every `--checkpoint-seconds` (default 60) and on SIGINT or
SIGTERM the outputs are written with `"complete": false` in train.json (the exit status is then
130 or 143); `--resume DIR/policy.pt` continues from the weights and the optimizer's state (the
stop rule's window starts empty).

Data-parallel A2C across processes: `torchrun --standalone --nproc_per_node N -m
koi.services.policy.learn.train --algo a2c ...` (gloo on CPU, nccl on CUDA). Each process steps its
own fish (seed + rank), gradients are averaged, and the stop rule sees every process's episodes
in (step, global env index) order; rank 0 writes the outputs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

import koi.services
from koi.services.policy.learn.a2c import A2C, A2CConfig, greedy_eval, uniform_start
from koi.services.policy.learn.env import CURVES, EnvConfig, FishEnv, PhysicsFishEnv, recoil_problem, speed_problem
from koi.services.policy.learn.nets import (CheckpointError, PolicyNet, ValueNet, load_checkpoint, make_checkpoint,
                                           weights_version)
from koi.services.policy.learn.stoprule import StopRule
from koi.services.runtime.flags import add_zenoh_flags
from koi.services.sim.surrogate import ModelError, SurrogateModel
from koi.services.helpfmt import HelpFormatter

DEFAULTS = {  # per algorithm; chosen by the runs reported on the learning issue (README "Measured")
    # gamma: the paper gives none (NOTES.md took 0.99); 0.9 reaches the bar in a quarter of the
    # episodes with one fish and a quarter of the time with 256, and generalises better to curves.
    # A2C's rollout 1 (an update after every step of the fish, as one fish learning online would):
    # fewer episodes to the bar than 2 with 1, 8 and 256 fish, in about the same time at 256.
    # A2C's one gradient step per update: at 256 fish, 4 took about half the episodes but left 2 of
    # 5 seeds at a policy that circles (1 of 5 with one step; both before the actor's near-uniform
    # start, a2c.uniform_start); with few fish, pass --minibatches 4
    "a2c": {"envs": 256, "lr": 1e-2, "rollout": 1, "entropy": 0.01, "gamma": 0.9, "minibatches": 1},
    "ppo": {"envs": 128, "lr": 5e-3, "rollout": 16, "entropy": 0.01, "gamma": 0.9, "minibatches": 4},
}


def _number(kind, lo=None, hi=None, lo_open=False, what="", hi_open=False):
    """An argparse type: `kind` (int or float) within [lo, hi] (open at lo with lo_open, at hi with hi_open)."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'a whole number' if kind is int else 'a number'}") from None
        if v != v or (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and (v >= hi if hi_open else v > hi)):
            raise argparse.ArgumentTypeError(f"{text} is out of range: {what}")
        return v

    return parse


POSITIVE_INT = _number(int, 1, what="at least 1")
COUNT = _number(int, 0, what="0 or more")
POSITIVE = _number(float, 0.0, lo_open=True, what="must be > 0")
NON_NEGATIVE = _number(float, 0.0, what="must be >= 0")
TAGS = {"entropy": "policy/entropy", "kl": "policy/kl", "learning_rate": "train/learning_rate"}
"""TensorBoard tag of each training statistic; the others are losses (`loss/<name>`)."""


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi train", description="Train a path-following policy on the surrogate "
                                 "(the paper's protocol by default).")
    ap.add_argument("--algo", choices=("a2c", "ppo"), default="a2c", help="a2c: the paper's actor-critic; "
                    "ppo: rsl-rl-lib's PPO (default a2c)")
    ap.add_argument("--recipe", choices=("deploy",), help="deploy: the project's recipe for a policy to deploy "
                    "(DAgger from the MPC reference on curves and the line, wide starts, camera-like noise, "
                    "randomised tables, 64x64; see services/policy/learn/recipe.py); explicit flags override it")
    ap.add_argument("--teacher-horizon", type=POSITIVE_INT, help="--recipe deploy: the MPC teacher's look-ahead, "
                    "steps (default 3)")
    ap.add_argument("--recoil", type=_number(float, 0.0, 1.0, hi_open=True, what="must be in [0, 1)"), nargs=2,
                    metavar=("LO", "HI"), help="--recipe deploy: the share of the previous step's turn a training "
                    "fish gives back, drawn per fish uniformly in [LO, HI] (default 0 0: none; e.g. 0 0.4)")
    ap.add_argument("--last-action", choices=("on", "off"), help="--recipe deploy: on: the policy also sees the "
                    "action its fish swam in the previous step (a second ONNX input, m_prev, with a default; the "
                    "policy service keeps it) (default on)")
    ap.add_argument("--last-obs", choices=("on", "off"), help="--recipe deploy: on: the policy also sees how its "
                    "observation changed since the previous step (a third ONNX input, obs_delta, default zeros; the "
                    "policy service keeps the previous observation) (default on)")
    ap.add_argument("--see-end", choices=("on", "off"), help="--recipe deploy: on: the policy also sees the arc "
                    "length from its projection to the path's end (a fourth ONNX input, s_left, m, default far; "
                    "guidance sends it in each obs), so it can plan where its last stride lands (default on)")
    ap.add_argument("--physics-rounds", type=COUNT, metavar="N", help="--recipe deploy: N more "
                    "student-driven rounds after its stop rule with the physics fish's torch port beside the "
                    "surrogate's fish (--physics-teacher labels its states; --fish-model picks the fish; none if "
                    "the time cap ended the first rounds) (default 3)")
    ap.add_argument("--physics-envs", type=POSITIVE_INT, metavar="N", help="--recipe deploy: physics fish of those "
                    "rounds (default 96)")
    ap.add_argument("--physics-teacher", choices=("table", "oracle"), help="--recipe deploy: who labels the physics "
                    "fish's states in those rounds: table: the MPC teacher planning with the surrogate table; oracle: "
                    "the MPC's cost with the physics fish itself as the model, one step ahead from the fish's whole "
                    "state (services/policy/oracle.py) (default oracle)")
    ap.add_argument("--physics-share", type=_number(float, 0.0, 1.0, lo_open=True, hi_open=True, what="must be in (0, 1)"),
                    metavar="P", help="--recipe deploy: the share of each minibatch drawn from the physics fish's "
                    "labels in those rounds (default: every label alike, so the physics fish's few weigh little)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the fish and the networks (default 0)")
    ap.add_argument("--envs", type=POSITIVE_INT, help="fish stepped together (default: a2c 256, ppo 128)")
    ap.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ... (default cpu)")
    ap.add_argument("--curve", choices=CURVES, default="line", help="train on the line (default) or on curves")
    ap.add_argument("--model", metavar="FILE", help="surrogate table (default: Table 1)")
    ap.add_argument("--d0", type=float, nargs=2, metavar=("LO", "HI"),
                    help="start offset to the right of the path, m (default: line 0 0.643, curves 0 0.3)")
    ap.add_argument("--alpha0", type=float, nargs=2, metavar=("LO", "HI"),
                    help="start heading relative to the path, rad (default -pi/4 pi/4)")
    ap.add_argument("--threshold", type=_number(float, -1.0, 1.0, lo_open=True, what="rewards lie in [-1, 1], so "
                    "the bar must be in (-1, 1]"), default=0.94,
                    help="stop when the mean reward of the last --window episodes reaches this (default 0.94)")
    ap.add_argument("--window", type=POSITIVE_INT, default=50, help="episodes in the stop rule's mean (default 50)")
    ap.add_argument("--max-seconds", type=POSITIVE, default=600.0, help="give up after this much wall time, s (default 600)")
    ap.add_argument("--max-episodes", type=COUNT, default=0, help="give up after this many episodes (default 0: no limit)")
    ap.add_argument("--lr", type=POSITIVE, help="learning rate (default: a2c 1e-2, ppo 5e-3); with ppo it is the "
                    "starting rate: rsl-rl's adaptive schedule then raises or lowers it to keep the KL near 0.01")
    ap.add_argument("--rollout", type=POSITIVE_INT, help="steps per fish per update (default: a2c 1, ppo 16)")
    ap.add_argument("--minibatches", type=POSITIVE_INT, help="gradient steps per update, each on its own share of "
                    "the update's samples (at most one per sample; ppo: per epoch) (default: a2c 1, ppo 4); with "
                    "a few fish, a2c reaches the bar in far fewer episodes with 4")
    ap.add_argument("--entropy", type=NON_NEGATIVE, help="entropy bonus coefficient (default 0.01)")
    ap.add_argument("--gamma", type=_number(float, 0.0, 1.0, lo_open=True, what="must be in (0, 1]"),
                    help="discount (the paper gives none; default 0.9)")
    ap.add_argument("--hidden", type=POSITIVE_INT, nargs="+", default=[20],
                    help="hidden layer sizes (default: 20, the paper's)")
    ap.add_argument("--obs-noise", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0], metavar=("V", "D", "ALPHA", "BETA"),
                    help="std of Gaussian noise on v (m/s), d (m), alpha, beta (rad) seen by the policy")
    ap.add_argument("--randomize-D", type=float, default=0.0, help="per-fish relative spread of the table's D")
    ap.add_argument("--randomize-speed", type=_number(float, 0.0, lo_open=True, what="must be > 0"), nargs=2,
                    default=[1.0, 1.0], metavar=("LO", "HI"), help="per-fish factor on all of the table's D, uniform "
                    "in [LO, HI] (default 1 1: none)")
    ap.add_argument("--randomize-A", type=float, default=0.0, help="per-fish spread of the table's A, rad")
    ap.add_argument("--randomize-bias", type=float, default=0.0,
                    help="per-fish turn added to every entry of A (a fish that drifts), half-width, rad per step")
    ap.add_argument("--randomize-split", type=float, default=0.0,
                    help="per-fish turn moved from A's second half beat to its first, half-width, rad")
    ap.add_argument("--engine", choices=("surrogate", "physics"), default="surrogate",
                    help="the fish trained on: the surrogate table (default) or the physics fish (its torch port; "
                         "u = X^m of --model drives it); the greedy line evaluation stays on the surrogate")
    ap.add_argument("--fish-model", metavar="FILE", help="--engine physics: the physics fish model (default: the shipped one)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the environment step (faster at large "
                    "--envs; costs a compile of 5-30 s at start)")
    ap.add_argument("--resume", metavar="CKPT", help="start from this checkpoint's weights and optimizer state "
                    "(a finished or an interrupted run's policy.pt)")
    ap.add_argument("--eval-episodes", type=POSITIVE_INT, default=1000,
                    help="fresh line episodes for the greedy evaluation (default 1000)")
    ap.add_argument("--checkpoint-seconds", type=NON_NEGATIVE, default=60.0,
                    help="write the outputs (marked incomplete) this often while training, s (default 60; 0: never)")
    ap.add_argument("--out", metavar="DIR", help="output folder (default runs/train-<time>)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--publish", action="store_true", help="send the trained policy to the policy services over Zenoh")
    ap.add_argument("--name", default="fish1", help="policy name to publish under (default fish1)")
    add_zenoh_flags(ap, fish=False)
    return ap


class _Ranks:
    """torch.distributed when launched by torchrun, else a single process."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1:
            import torch.distributed as dist

            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
            self.dist = dist

    def gather(self, obj) -> list:
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        self.dist.all_gather_object(out, obj)
        return out

    def broadcast_module(self, module: torch.nn.Module) -> None:
        if self.world > 1:
            for p in module.parameters():
                self.dist.broadcast(p.data, src=0)

    def close(self) -> None:
        """Wait for every rank (rank 0 writes the outputs last), then leave the group together:
        a rank that tears its group down while another still works can abort the process."""
        if self.world > 1:
            self.dist.barrier()
            self.dist.destroy_process_group()


def explicit_flags(ap: argparse.ArgumentParser, argv) -> dict:
    """The options given on the command line (dest -> value), defaults left out."""
    import copy

    quiet = copy.deepcopy(ap)
    for action in quiet._actions:
        action.default = argparse.SUPPRESS
    return vars(quiet.parse_args(argv))


def main(argv=None) -> int:
    ap = parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    a = ap.parse_args(argv)
    problem = speed_problem(a.randomize_speed)
    if problem:
        ap.error(f"--randomize-speed: {problem}")
    if a.recipe:
        return _main_recipe(ap, a, argv)
    for flag in ("teacher_horizon", "recoil", "last_action", "last_obs", "see_end", "physics_rounds", "physics_envs",
                 "physics_teacher", "physics_share"):
        if getattr(a, flag) is not None:
            ap.error(f"--{flag.replace('_', '-')} belongs to --recipe deploy")
    d = DEFAULTS[a.algo]
    for name in ("envs", "lr", "rollout", "entropy", "gamma", "minibatches"):
        if getattr(a, name) is None:
            setattr(a, name, d[name])
    if a.algo == "ppo" and a.minibatches > a.envs * a.rollout:
        ap.error(f"--minibatches {a.minibatches}: ppo's update has {a.envs * a.rollout} samples (--envs x --rollout), "
                 f"fewer than its minibatches")
    try:
        model = SurrogateModel.load(a.model) if a.model else SurrogateModel.default()
    except ModelError as exc:
        ap.exit(2, f"koi train: error: {exc}\n")
    resume = None
    if a.resume:
        try:
            _, resume = load_checkpoint(a.resume)
        except CheckpointError as exc:
            ap.exit(2, f"koi train: error: --resume {a.resume}: {exc}\n")
        if list(resume["net"]["hidden"]) != list(a.hidden):
            ap.exit(2, f"koi train: error: --resume has hidden layers {resume['net']['hidden']}, not {a.hidden}\n")
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        ap.exit(2, "koi train: error: --device cuda asked for, but torch sees no CUDA device\n")

    ranks = _Ranks(a.device)
    device = a.device if not (ranks.world > 1 and a.device.startswith("cuda")) else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    torch.manual_seed(a.seed)
    starts = {}
    if a.d0:
        starts["d0" if a.curve == "line" else "curve_d0"] = tuple(a.d0)
    if a.alpha0:
        starts["alpha0"] = tuple(a.alpha0)
    env_cfg = EnvConfig(n_envs=a.envs, curve=a.curve, **starts, obs_noise=tuple(a.obs_noise), randomize_D=a.randomize_D,
                        randomize_A=a.randomize_A, randomize_bias=a.randomize_bias, randomize_speed=tuple(a.randomize_speed),
                        randomize_split=a.randomize_split, seed=a.seed * 1000 + ranks.rank, device=device, model=model,
                        compile=a.compile)
    if a.engine == "physics":
        if a.compile:
            ap.error("--compile does not apply to --engine physics")
        from koi.services.sim.fishmodel import FishModel, FishModelError

        try:
            fish_model = FishModel.load(a.fish_model) if a.fish_model else FishModel.default()
        except FishModelError as exc:
            ap.exit(2, f"koi train: error: {exc}\n")
        env = PhysicsFishEnv(env_cfg, fish_model)
    else:
        if a.fish_model:
            ap.error("--fish-model needs --engine physics")
        env = FishEnv(env_cfg)
    stop = StopRule(a.threshold, a.window)
    out = Path(a.out or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}")
    if ranks.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    pending: list[list[float]] = []
    on_finished = pending.append  # one list per step (env-index order), merged across ranks below

    if a.algo == "a2c":
        actor, critic = PolicyNet(tuple(a.hidden)), ValueNet(tuple(a.hidden))
        uniform_start(actor)
        if resume:
            actor.load_state_dict(resume["actor"])
            if resume.get("critic"):
                critic.load_state_dict(resume["critic"])
        ranks.broadcast_module(actor)
        ranks.broadcast_module(critic)
        algo = A2C(actor, critic, A2CConfig(gamma=a.gamma, lr=a.lr, rollout=a.rollout, entropy_coef=a.entropy,
                                            minibatches=a.minibatches), device)
        if resume and resume.get("optimizer") and resume.get("algo") == "a2c":
            algo.optimizer.load_state_dict(resume["optimizer"])
    else:
        if ranks.world > 1:
            ap.exit(2, "koi train: error: PPO runs in one process (Koi does not wire in rsl-rl's multi-GPU mode); "
                       "data-parallel workers under torchrun are --algo a2c's\n")
        from koi.services.policy.learn.rsl import PPO

        algo = PPO(env, on_finished, tuple(a.hidden), a.lr, a.rollout, a.entropy, a.gamma, device, a.minibatches)
        if resume:
            algo.load_actor_critic(resume["actor"], resume.get("critic"),
                                   resume.get("optimizer") if resume.get("algo") == "ppo" else None)

    resumed = None
    if resume:  # what was loaded, so that a resume can be checked against its checkpoint
        loaded = algo.actor if a.algo == "a2c" else algo.actor_net()
        resumed = {"from": str(a.resume), "checkpoint_version": resume.get("version"),
                   "loaded_weights_version": weights_version(_cpu_copy(loaded)),
                   "optimizer_state": bool(resume.get("optimizer")) and resume.get("algo") == a.algo}
    writer = None
    if ranks.rank == 0:
        from tensorboard.compat.proto.summary_pb2 import Summary
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import scalar

        writer = SummaryWriter(str(out / "tb"))
    bar = None
    if ranks.rank == 0 and not a.no_progress:
        from tqdm import tqdm

        bar = tqdm(unit="ep", desc=f"{a.algo} {a.curve}", file=sys.stderr, dynamic_ncols=True)
    interrupted: list[int] = []  # the signal that asked to stop, if any

    def on_signal(signum, _frame):
        if interrupted:  # a second one: stop now, without saving
            raise KeyboardInterrupt
        interrupted.append(signum)

    if ranks.rank == 0 or ranks.world == 1:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)

    def log_scalars(it: int, losses: dict) -> None:
        if writer is None:
            return
        if stop.episodes:
            writer.add_scalar("reward/mean_last_window", stop.mean, stop.episodes)
        # the iteration's values as one event (TensorBoard splits them by tag): an event cost about
        # 75 us here: logging an A2C iteration took 453 us (some 8 % of it at 256 fish) with one event a value
        values = [(TAGS.get(k, f"loss/{k}"), v) for k, v in losses.items()] + [("train/episodes", stop.episodes)]
        summary = Summary(value=[v for tag, x in values for v in scalar(tag, x).value])
        writer._get_file_writer().add_summary(summary, it)

    def save(wall: float, reason: str, complete: bool, greedy: float | None, in_sync: bool | None, env_steps: int):
        """Write policy.pt, policy.onnx, learning_curve.png and train.json (rank 0)."""
        actor_cpu = _cpu_copy(algo.actor if a.algo == "a2c" else algo.actor_net())
        critic = algo.critic if a.algo == "a2c" else algo.critic_net()
        cfg = {k: v for k, v in vars(a).items() if k not in ("connect", "listen", "cfg", "config", "mode")}
        train = {
            "complete": complete, "reached": stop.reached, "stopped_by": reason, "episodes": stop.episodes,
            "episodes_to_threshold": stop.reached_at, "env_steps": env_steps,
            "env_steps_to_threshold": env_steps if stop.reached else None, "iterations": it,
            "wall_s": wall, "first_window_mean": sum(stop.history[:a.window]) / max(1, len(stop.history[:a.window])),
            "window_mean_at_threshold": stop.mean_at_reach, "final_window_mean": stop.mean,
            "greedy_eval": {"episodes": a.eval_episodes, "mean_reward": greedy} if greedy is not None else None,
            "threshold": a.threshold, "window": a.window, "seed": a.seed, "workers": ranks.world,
            "replicas_in_sync": in_sync, "resumed": resumed,
            "paper": {"episodes_to_threshold": 350, "wall_s": 50 * 60},
        }
        ck = make_checkpoint(actor_cpu, a.algo, model.X, model.to_dict(), cfg, train, critic, algo.optimizer)
        write_outputs(out, ck, actor_cpu, stop.history, a.window, a.threshold,
                      f"{a.algo} on the {a.curve}: {stop.episodes} episodes, {wall:.1f} s"
                      + ("" if complete else " (incomplete)"),
                      {"env": {k: v for k, v in asdict(env_cfg).items() if k != "model"}}, model)
        return ck

    t0 = time.perf_counter()
    last_save = t0
    obs = env.observations()
    it = 0
    losses: dict = {}
    reason = "threshold"
    while not stop.reached:
        if a.algo == "a2c":
            obs, losses = algo.iteration(env, obs, on_finished)
            losses["learning_rate"] = a.lr
        else:
            losses = algo.iteration()
        it += 1
        elapsed = time.perf_counter() - t0
        # one collective a round: every rank's finished episodes, whether its clock ran out, and
        # whether it was asked to stop
        merged = ranks.gather((pending, elapsed > a.max_seconds, bool(interrupted)))
        before = stop.episodes
        for step in range(len(pending)):
            for r in range(ranks.world):
                stop.add(merged[r][0][step])
        pending.clear()
        out_of_time = any(m[1] for m in merged)
        if bar is not None:
            bar.update(stop.episodes - before)
            bar.set_postfix(mean50=f"{stop.mean:.3f}", s=f"{elapsed:.0f}")
        log_scalars(it, losses)
        if any(m[2] for m in merged) and not stop.reached:
            reason = "interrupted"
            break
        # stop.episodes is the same on every rank, so the episode budget needs no collective
        if (out_of_time or (a.max_episodes and stop.episodes >= a.max_episodes)) and not stop.reached:
            reason = "max_seconds" if out_of_time else "max_episodes"
            break
        if ranks.rank == 0 and a.checkpoint_seconds and time.perf_counter() - last_save >= a.checkpoint_seconds:
            save(time.perf_counter() - t0, "running", False, None, None, env.total_steps * ranks.world)
            last_save = time.perf_counter()
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    env_steps = sum(ranks.gather(env.total_steps))

    actor = algo.actor if a.algo == "a2c" else algo.actor_net()
    synced = ranks.gather(torch.cat([q.detach().cpu().flatten() for q in actor.parameters()]).tolist())
    in_sync = all(s == synced[0] for s in synced)
    status = 0
    if ranks.rank == 0:
        greedy = greedy_eval(_cpu_copy(actor), FishEnv(EnvConfig(n_envs=a.eval_episodes, curve="line",
                                                                 seed=a.seed + 10007, model=model)))
        log_scalars(it, losses)  # the final state, whatever the logging cadence
        if writer is not None:
            writer.add_scalar("reward/greedy_eval", greedy, it)
        ck = save(wall, reason, reason != "interrupted", greedy, in_sync, env_steps)
        if writer is not None:
            writer.close()
        if reason == "interrupted":
            signum = interrupted[0]
            status = 128 + signum
            print(f"{a.algo}: interrupted by {signal.Signals(signum).name} after {stop.episodes} episodes, "
                  f"{wall:.1f} s; the policy so far is in {out}/ (train.json: complete false; continue with "
                  f"--resume {out / 'policy.pt'})", file=sys.stderr)
        else:
            if stop.reached:  # the bar's episode and window, not the ends that came in the same update after it
                state = (f"reached the threshold {a.threshold} at episode {stop.reached_at} (last-{a.window} mean "
                         f"{stop.mean_at_reach:.3f}); stopped after {stop.episodes} episodes")
            else:
                state = (f"did not reach ({reason}) the threshold {a.threshold} after {stop.episodes} episodes "
                         f"(last-{a.window} mean {stop.mean:.3f})")
            print(f"{a.algo}: {state}, {env_steps} env steps, {wall:.1f} s; greedy {greedy:.3f} over "
                  f"{a.eval_episodes} fresh episodes; version {ck['version']}; outputs in {out}/")
        if a.publish and reason != "interrupted":
            from koi.services.policy.push import push

            push(a, out / "policy.pt", a.name)
    ranks.close()
    if ranks.world > 1:
        # a torchrun worker leaves here, outputs written and the group destroyed: skip the
        # interpreter's teardown, where gloo's C++ threads can still abort the process ("terminate
        # called without an active exception", SIGABRT; pytorch/pytorch#190489 and #179291), as a
        # CI run saw once on rank 1 after a complete run
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _main_recipe(ap: argparse.ArgumentParser, a, argv) -> int:
    from koi.services.policy.learn import recipe

    explicit = explicit_flags(ap, argv)
    wrong = [f"--{n.replace('_', '-')}" for n in recipe.NOT_APPLICABLE if n in explicit]
    if wrong:
        ap.error(f"{', '.join(wrong)} do{'es' if len(wrong) == 1 else ''} not apply to --recipe {a.recipe} "
                 f"(it imitates the MPC by DAgger; see koi help train)")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        ap.exit(2, "koi train: error: --recipe deploy runs in one process\n")
    if a.teacher_horizon is not None and a.teacher_horizon > 3:
        ap.error("--teacher-horizon must be 1..3 (7^H sequences per fish and step)")
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        ap.exit(2, "koi train: error: --device cuda asked for, but torch sees no CUDA device\n")
    try:
        model = SurrogateModel.load(a.model) if a.model else SurrogateModel.default()
    except ModelError as exc:
        ap.exit(2, f"koi train: error: {exc}\n")
    problem = recoil_problem(model.effects, a.recoil if a.recoil is not None else recipe.DEPLOY["recoil"])
    if problem:
        ap.error(f"--recoil: {problem}")
    fish_model = None
    no_rounds = (a.physics_rounds if a.physics_rounds is not None else recipe.DEPLOY["physics_rounds"]) == 0
    for flag in ("fish_model", "physics_teacher", "physics_share"):
        if getattr(a, flag) is not None and no_rounds:
            ap.error(f"--{flag.replace('_', '-')} with --recipe deploy needs --physics-rounds N (N > 0)")
    if a.fish_model:
        from koi.services.sim.fishmodel import FishModel, FishModelError

        try:
            fish_model = FishModel.load(a.fish_model)
        except FishModelError as exc:
            ap.exit(2, f"koi train: error: {exc}\n")
    out = Path(a.out or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    doc = recipe.run(a, explicit, model, out, fish_model=fish_model)
    if doc["signal"]:
        return 128 + doc["signal"]
    if a.publish:
        from koi.services.policy.push import push

        push(a, out / "policy.pt", a.name)
    return 0


def write_outputs(out: Path, ck: dict, actor_cpu: PolicyNet, history: list[float], window: int, threshold: float,
                  title: str, extra: dict, model: SurrogateModel) -> dict:
    """Write policy.pt (the checkpoint ck), policy.onnx, learning_curve.png and train.json (its
    train and config from ck, then `extra`), each file replaced whole; returns train.json's content."""
    from koi.services.policy.learn.export import export_onnx
    from koi.services.policy.learn.plots import learning_curve

    _atomic(out / "policy.pt", lambda f: torch.save(ck, f))
    _atomic(out / "policy.onnx", lambda f: export_onnx(
        actor_cpu, f, {"koi_policy": f"{ck['algo']}/{ck['version']}", "obs_order": "t_a,v,d,alpha,beta"}))
    learning_curve(history, window, threshold, out / "learning_curve.png", title)
    doc = {"koi_version": koi.services.__version__, "version": ck["version"], "complete": ck["train"]["complete"],
           "train": ck["train"], "config": ck["config"], **extra, "model_source": model.source,
           "host": platform.node(), "torch": torch.__version__}
    _atomic(out / "train.json", lambda f: f.write_bytes(json.dumps(doc, indent=1, default=str).encode()))
    return doc


def _cpu_copy(actor: torch.nn.Module) -> PolicyNet:
    """The actor's weights in a PolicyNet on the CPU, in eval mode (training goes on with the original)."""
    net = PolicyNet(tuple(actor.hidden), actor.activation, actor.last_action, actor.last_obs, actor.see_end)
    net.load_state_dict({k: v.detach().cpu() for k, v in actor.state_dict().items()})
    return net.eval()


def _atomic(path: Path, write) -> None:
    """write(tmp_path) then rename over path: an interrupted write never leaves a half file."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


if __name__ == "__main__":
    sys.exit(main())
