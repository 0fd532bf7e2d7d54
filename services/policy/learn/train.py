"""`koi train`: the paper's training protocol on the batched surrogate, with A2C or PPO.

Defaults follow section 3.6 and NOTES.md: a straight line in open water, starts on its right with
d(0) ~ U(0, R_E) and alpha(0) ~ U(-pi/4, pi/4), k_max = 100, and training stops when the mean
reward of the last 50 finished episodes reaches 0.94 (`--threshold`). Because a lucky window can
cross the bar, train.json also reports the greedy policy's mean episode reward over 1000 fresh
line episodes.

Writes to --out: policy.pt (the checkpoint, see nets.py), policy.onnx, train.json,
learning_curve.png and tb/ (TensorBoard). `--publish` sends the trained policy to the policy
services serving `--name` over Zenoh.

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
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

import koi.services
from koi.services.policy.learn.a2c import A2C, A2CConfig, greedy_eval
from koi.services.policy.learn.env import CURVES, EnvConfig, FishEnv
from koi.services.policy.learn.nets import CheckpointError, PolicyNet, ValueNet, load_checkpoint, make_checkpoint
from koi.services.policy.learn.stoprule import StopRule
from koi.services.runtime.flags import add_zenoh_flags
from koi.services.sim.surrogate import ModelError, SurrogateModel

DEFAULTS = {  # per algorithm; chosen by the runs reported on the learning issue
    "a2c": {"envs": 256, "lr": 1e-2, "rollout": 2, "entropy": 0.01},
    "ppo": {"envs": 256, "lr": 3e-3, "rollout": 16, "entropy": 0.01},
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="koi train", description="Train a path-following policy on the surrogate "
                                 "(the paper's protocol by default).")
    ap.add_argument("--algo", choices=("a2c", "ppo"), default="a2c", help="a2c: the paper's actor-critic; "
                    "ppo: rsl-rl-lib's PPO (default a2c)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, help="fish stepped together (default: 256)")
    ap.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ... (default cpu)")
    ap.add_argument("--curve", choices=CURVES, default="line", help="train on the line (default) or on curves")
    ap.add_argument("--model", metavar="FILE", help="surrogate table (default: Table 1)")
    ap.add_argument("--d0", type=float, nargs=2, metavar=("LO", "HI"),
                    help="start offset to the right of the path, m (default: line 0 0.643, curves 0 0.3)")
    ap.add_argument("--alpha0", type=float, nargs=2, metavar=("LO", "HI"),
                    help="start heading relative to the path, rad (default -pi/4 pi/4)")
    ap.add_argument("--threshold", type=float, default=0.94, help="stop at this mean of the last 50 episodes")
    ap.add_argument("--window", type=int, default=50, help="episodes in the stop rule's mean (default 50)")
    ap.add_argument("--max-seconds", type=float, default=600.0, help="give up after this much wall time")
    ap.add_argument("--max-episodes", type=int, default=0, help="give up after this many episodes (0: no limit)")
    ap.add_argument("--lr", type=float, help="learning rate (default: a2c 1e-2, ppo 3e-3)")
    ap.add_argument("--rollout", type=int, help="steps per fish per update (default: a2c 2, ppo 16)")
    ap.add_argument("--entropy", type=float, help="entropy bonus coefficient (default 0.01)")
    ap.add_argument("--gamma", type=float, default=0.99, help="discount (the paper gives none; default 0.99)")
    ap.add_argument("--hidden", type=int, nargs="+", default=[20], help="hidden layer sizes (default: 20, the paper's)")
    ap.add_argument("--obs-noise", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0], metavar=("V", "D", "ALPHA", "BETA"),
                    help="std of Gaussian noise on v (m/s), d (m), alpha, beta (rad) seen by the policy")
    ap.add_argument("--randomize-D", type=float, default=0.0, help="per-fish relative spread of the table's D")
    ap.add_argument("--randomize-A", type=float, default=0.0, help="per-fish spread of the table's A, rad")
    ap.add_argument("--compile", action="store_true", help="torch.compile the environment step (faster at large "
                    "--envs; costs a compile of 5-30 s at start)")
    ap.add_argument("--resume", metavar="CKPT", help="start from this checkpoint's weights (and optimizer, a2c)")
    ap.add_argument("--eval-episodes", type=int, default=1000, help="fresh line episodes for the greedy evaluation")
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


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    d = DEFAULTS[a.algo]
    a.envs = a.envs or d["envs"]
    a.lr = a.lr if a.lr is not None else d["lr"]
    a.rollout = a.rollout or d["rollout"]
    a.entropy = a.entropy if a.entropy is not None else d["entropy"]
    if a.envs < 1 or a.rollout < 1 or a.window < 1 or a.lr <= 0 or a.max_seconds <= 0:
        ap.error("--envs, --rollout, --window, --lr and --max-seconds must be positive")
    if not 0 < a.gamma <= 1:
        ap.error("--gamma must be in (0, 1]")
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
                        randomize_A=a.randomize_A, seed=a.seed * 1000 + ranks.rank, device=device, model=model,
                        compile=a.compile)
    env = FishEnv(env_cfg)
    stop = StopRule(a.threshold, a.window)
    out = Path(a.out or f"runs/train-{time.strftime('%Y%m%d-%H%M%S')}")
    if ranks.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    pending: list[list[float]] = []
    on_finished = pending.append  # one list per step (env-index order), merged across ranks below

    if a.algo == "a2c":
        actor, critic = PolicyNet(tuple(a.hidden)), ValueNet(tuple(a.hidden))
        if resume:
            actor.load_state_dict(resume["actor"])
            if resume.get("critic"):
                critic.load_state_dict(resume["critic"])
        ranks.broadcast_module(actor)
        ranks.broadcast_module(critic)
        algo = A2C(actor, critic, A2CConfig(gamma=a.gamma, lr=a.lr, rollout=a.rollout, entropy_coef=a.entropy), device)
        if resume and resume.get("optimizer") and resume.get("algo") == "a2c":
            algo.optimizer.load_state_dict(resume["optimizer"])
    else:
        if ranks.world > 1:
            ap.exit(2, "koi train: error: PPO across processes is rsl-rl's multi-GPU mode (NCCL, one GPU per process); "
                       "use --algo a2c for CPU workers\n")
        from koi.services.policy.learn.rsl import PPO

        algo = PPO(env, on_finished, tuple(a.hidden), a.lr, a.rollout, a.entropy, a.gamma, device)
        if resume:
            algo.load_actor_critic(resume["actor"], resume.get("critic"))

    writer = None
    if ranks.rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
    bar = None
    if ranks.rank == 0 and not a.no_progress:
        from tqdm import tqdm

        bar = tqdm(unit="ep", desc=f"{a.algo} {a.curve}", file=sys.stderr, dynamic_ncols=True)
    t0 = time.perf_counter()
    obs = env.observations()
    it = 0
    losses: dict = {}
    reason = "threshold"
    while not stop.reached:
        if a.algo == "a2c":
            obs, losses = algo.iteration(env, obs, on_finished)
        else:
            losses = algo.iteration()
        it += 1
        elapsed = time.perf_counter() - t0
        # one collective a round: every rank's finished episodes and whether its clock ran out
        merged = ranks.gather((pending, elapsed > a.max_seconds))
        before = stop.episodes
        for step in range(len(pending)):
            for r in range(ranks.world):
                stop.add(merged[r][0][step])
        pending.clear()
        out_of_time = any(m[1] for m in merged)
        if bar is not None:
            bar.update(stop.episodes - before)
            bar.set_postfix(mean50=f"{stop.mean:.3f}", s=f"{elapsed:.0f}")
        if writer is not None and it % 10 == 0:
            writer.add_scalar("reward/mean_last_window", stop.mean, stop.episodes)
            for k, v in losses.items():
                writer.add_scalar(f"loss/{k}", v, it)
        # stop.episodes is the same on every rank, so the episode budget needs no collective
        if (out_of_time or (a.max_episodes and stop.episodes >= a.max_episodes)) and not stop.reached:
            reason = "max_seconds" if out_of_time else "max_episodes"
            break
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    env_steps = sum(ranks.gather(env.total_steps))

    actor = algo.actor if a.algo == "a2c" else algo.actor_net()
    critic = algo.critic if a.algo == "a2c" else algo.critic_net()
    actor = actor.cpu().eval()
    synced = ranks.gather(torch.cat([q.detach().flatten() for q in actor.parameters()]).tolist())
    in_sync = all(s == synced[0] for s in synced)
    if ranks.rank == 0:
        greedy = greedy_eval(actor, FishEnv(EnvConfig(n_envs=a.eval_episodes, curve="line", seed=a.seed + 10007, model=model)))
        cfg = {k: v for k, v in vars(a).items() if k not in ("connect", "listen", "cfg", "config", "mode")}
        train = {
            "reached": stop.reached, "stopped_by": reason, "episodes": stop.episodes,
            "episodes_to_threshold": stop.reached_at, "env_steps": env_steps,
            "env_steps_to_threshold": env_steps if stop.reached else None, "iterations": it,
            "wall_s": wall, "first_window_mean": sum(stop.history[:a.window]) / max(1, len(stop.history[:a.window])),
            "window_mean_at_threshold": stop.mean_at_reach, "final_window_mean": stop.mean, "greedy_eval": {"episodes": a.eval_episodes, "mean_reward": greedy},
            "threshold": a.threshold, "window": a.window, "seed": a.seed, "workers": ranks.world,
            "replicas_in_sync": in_sync,
            "paper": {"episodes_to_threshold": 350, "wall_s": 50 * 60},
        }
        opt = algo.optimizer if a.algo == "a2c" else None
        ck = make_checkpoint(actor, a.algo, model.X, model.to_dict(), cfg, train, critic, opt)
        torch.save(ck, out / "policy.pt")
        from koi.services.policy.learn.export import export_onnx
        from koi.services.policy.learn.plots import learning_curve

        export_onnx(actor, out / "policy.onnx", {"koi_policy": f"{a.algo}/{ck['version']}", "obs_order": "t_a,v,d,alpha,beta"})
        learning_curve(stop.history, a.window, a.threshold, out / "learning_curve.png",
                       f"{a.algo} on the {a.curve}: {stop.episodes} episodes, {wall:.1f} s")
        doc = {"koi_version": koi.services.__version__, "version": ck["version"], "train": train, "config": cfg,
               "env": {k: v for k, v in asdict(env_cfg).items() if k != "model"}, "model_source": model.source,
               "host": platform.node(), "torch": torch.__version__}
        (out / "train.json").write_text(json.dumps(doc, indent=1, default=str))
        if writer is not None:
            writer.close()
        status = "reached" if stop.reached else f"did not reach ({reason})"
        print(f"{a.algo}: {status} the threshold {a.threshold} after {stop.episodes} episodes, {env_steps} env steps, "
              f"{wall:.1f} s; last-{a.window} mean {stop.mean:.3f}; greedy {greedy:.3f} over {a.eval_episodes} "
              f"fresh episodes; version {ck['version']}; outputs in {out}/")
        if a.publish:
            from koi.services.policy.push import push

            push(a, out / "policy.pt", a.name)
    ranks.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
