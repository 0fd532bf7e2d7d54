"""Imitation of the MPC reference by DAgger: the learning half of `koi train --recipe deploy`.

The teacher is the look-ahead controller of `koi.services.policy.mpc` (its `plan`, batched in
torch over every fish of the batched environment): it knows the pose, the path and the table, the
student sees only s_k = [t_a, v, d, alpha, beta] (with the camera-like noise of the recipe) and,
if its net has `last_action`, the action its fish swam in the previous step (exact: the policy
service knows what it sent), and if it has `last_obs`, the change of what it saw since the
previous step (`obs_delta`, noise and all, as the policy service computes it), and if it has
`see_end`, the arc length left to its path's end (`s_left`, as guidance sends it). Each round the fish
swim `steps_per_round` steps; the teacher labels every state they visit; the student is fitted to
all labels so far (cross-entropy against soft labels: the softmin of the teacher's least cost of
each first action, temperature `tau` metres, so near-ties between actions teach a near-even choice
instead of an arbitrary one). Round 0 is driven by the teacher, the later rounds by the student's
greedy actions (DAgger, Ross et al. 2011: the student learns to recover
from the states its own mistakes lead to).

Stop rule: after at least `min_rounds` student-driven rounds, stop when the student's mean
episode reward on the training curves has not beaten its best by `min_gain` for `patience`
rounds, or after `max_rounds`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from koi.services.policy.base import obs_delta
from koi.services.policy.learn.env import FishEnv, PhysicsFishEnv
from koi.services.policy.learn.nets import PolicyNet
from koi.services.policy.mpc import MPCConfig, plan


@dataclass(frozen=True)
class DaggerConfig:
    """horizon: the teacher's look-ahead, steps; tau: soft-label temperature, m of cost; lr: Adam's
    rate; batch: minibatch size; first_updates / updates: gradient steps after round 0 / each later
    round; steps_per_round: env steps per round; min_rounds, max_rounds, patience, min_gain: the
    stop rule (module docstring; min_gain in mean episode reward); physics_share: the share of each
    minibatch drawn from the physics fish's labels once there are any (None: every label alike)."""

    horizon: int = 2
    tau: float = 0.003
    lr: float = 3e-3
    batch: int = 1024
    first_updates: int = 1500
    updates: int = 800
    steps_per_round: int = 100
    min_rounds: int = 3
    max_rounds: int = 12
    patience: int = 2
    min_gain: float = 0.0005
    physics_share: float | None = None


def teacher(env: FishEnv, cfg: MPCConfig, privileged: bool = True):
    """(action [N], least cost of each first action [N, 7]) of the MPC for every fish of env; a
    privileged teacher plans with each fish's own (randomised) table, else with the nominal one."""
    D, A = (env.D, env.A) if privileged else (env.D0, env.A0)
    return plan(env.table, D, A, env.ramp_base, env.h, env.effects, env.x, env.y, env.yaw, env.k,
                env.m_prev, env.turn_prev, env.i_prev, env.rows, cfg)


def soft_labels(cost, tau: float):
    """Softmin over the first actions' costs [N, 7] at temperature tau (m): the label distribution."""
    return torch.softmax(-(cost - cost.min(dim=1, keepdim=True).values) / tau, dim=1)


class Dagger:
    """The student, its optimiser and the aggregated labels; `round(envs, student_drives)`."""

    def __init__(self, actor: PolicyNet, cfg: DaggerConfig, mpc: MPCConfig, seed: int, oracle: MPCConfig | None = None):
        self.actor, self.cfg, self.mpc, self.oracle = actor, cfg, mpc, oracle
        self.optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
        self.obs: list[torch.Tensor] = []
        self.labels: list[torch.Tensor] = []
        self.physics: list[bool] = []  # per stored chunk: labelled on the physics fish
        self.gen = torch.Generator().manual_seed(seed)
        self.history: list[float] = []  # mean reward of every finished episode, in order
        self.episodes = 0

    def collect(self, envs: list[FishEnv], student_drives: bool) -> list[float]:
        """Swim every env `steps_per_round` steps; returns each env's mean finished-episode reward."""
        sums = [0.0] * len(envs)
        counts = [0] * len(envs)
        obs = [e.observations() for e in envs]
        prev = [o.clone() for o in obs]  # each fish's s_{k-1} as seen (its s_k at a run's first step)
        for _ in range(self.cfg.steps_per_round):
            for j, env in enumerate(envs):
                m_t, cost = self.label(env)
                # [N, 12]: s_k, m_prev, s_k - s_{k-1}, s_left
                seen = torch.cat([obs[j].float(), env.last_actions(), obs_delta(obs[j], prev[j]).float(),
                                  env.ends_ahead()], dim=1)
                self.obs.append(seen.cpu())
                self.labels.append(soft_labels(cost, self.cfg.tau).float().cpu())
                self.physics.append(isinstance(env, PhysicsFishEnv))
                if student_drives:
                    with torch.no_grad():
                        m = torch.argmax(self._logits(seen), dim=-1)
                else:
                    m = m_t
                new, _, done, info = env.step(m)
                prev[j] = torch.where(done[:, None], new, obs[j])  # a reset fish starts afresh
                obs[j] = new
                if bool(done.any()):
                    ep = info["episode_reward"][done].double().cpu()
                    sums[j] += float(ep.sum())
                    counts[j] += int(ep.numel())
                    if j == 0:
                        self.history.extend(ep.tolist())
                    self.episodes += int(ep.numel())
        return [s / c if c else math.nan for s, c in zip(sums, counts)]

    def label(self, env: FishEnv):
        """The teacher's (action [N], first actions' costs [N, 7]) for env's fish: on the physics
        fish with an `oracle` config, the oracle planner's (the physics fish as its model), else the
        MPC's with the table (`teacher`)."""
        if self.oracle is not None and isinstance(env, PhysicsFishEnv):
            return env.oracle(self.oracle).plan(env.table, env.X, env.i_prev, env.rows)
        return teacher(env, self.mpc)

    def _logits(self, seen: torch.Tensor) -> torch.Tensor:
        """The student's logits for stored inputs [B, 12] (s_k, m_prev, obs_delta, s_left; a net
        reads what it was built with)."""
        seen = seen.to(next(self.actor.parameters()).device)
        return self.actor(seen[:, :5], seen[:, 5:6], seen[:, 6:11], seen[:, 11:12])

    def fit(self, updates: int) -> float:
        """`updates` minibatch steps of cross-entropy on all labels so far; the last minibatch's loss."""
        X, Y = torch.cat(self.obs), torch.cat(self.labels)
        dev = next(self.actor.parameters()).device
        loss = torch.zeros(())
        draw = self._sampler()
        for _ in range(updates):
            idx = draw()
            logits = self._logits(X[idx])
            loss = -(Y[idx].to(dev) * torch.log_softmax(logits, dim=-1)).sum(dim=-1).mean()
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
        return float(loss.detach())

    def _sampler(self):
        """A function drawing one minibatch's indices into the stored labels: uniformly, or with
        `physics_share` of them among the physics fish's labels and the rest among the others. On the
        CPU, where the labels are kept (a minibatch goes to the student's device in `fit`)."""
        batch, share = self.cfg.batch, self.cfg.physics_share
        flags = torch.cat([torch.full((o.shape[0],), p, device="cpu") for o, p in zip(self.obs, self.physics)])
        n = flags.shape[0]
        if share is None or not bool(flags.any()) or bool(flags.all()):
            return lambda: torch.randint(0, n, (batch,), generator=self.gen, device="cpu")
        phys, rest = torch.nonzero(flags)[:, 0], torch.nonzero(~flags)[:, 0]
        k = round(share * batch)

        def draw():
            a = phys[torch.randint(0, phys.shape[0], (k,), generator=self.gen, device="cpu")]
            b = rest[torch.randint(0, rest.shape[0], (batch - k,), generator=self.gen, device="cpu")]
            return torch.cat([a, b])
        return draw

    def agreement(self, n: int = 50_000) -> float:
        """Share of (the last n) labelled states where the student's greedy action is the teacher's."""
        X, Y = torch.cat(self.obs)[-n:], torch.cat(self.labels)[-n:]
        with torch.no_grad():
            a = torch.argmax(self._logits(X), dim=-1).cpu()
        return float((a == torch.argmax(Y, dim=-1)).float().mean())

    def one_round(self, envs: list[FishEnv], r: int, student_drives: bool, updates: int, t0: float, log=None) -> dict:
        """Round r: swim (`collect`), then `updates` gradient steps; its train.json row (wall_s since t0)."""
        returns = self.collect(envs, student_drives)
        loss = self.fit(updates)
        row = {"round": r, "driver": "student" if student_drives else "teacher", "returns": returns, "loss": loss,
               "agreement": self.agreement(), "labels": sum(o.shape[0] for o in self.obs),
               "wall_s": time.perf_counter() - t0}
        if log:
            log(row)
        return row

    @staticmethod
    def _cut(t0: float, max_seconds: float, interrupted) -> str | None:
        """Why to stop after this round, if the caller asked to (interrupted) or the time is up."""
        if interrupted():
            return "interrupted"
        if time.perf_counter() - t0 > max_seconds:
            return "max_seconds"
        return None

    def train(self, envs: list[FishEnv], max_seconds: float, log=None, interrupted=lambda: False) -> dict:
        """Rounds until the stop rule (or max_seconds, or interrupted() after a round); returns the
        figures for train.json."""
        cfg = self.cfg
        t0 = time.perf_counter()
        rounds, best, since_best, reason = [], -math.inf, 0, "max_rounds"
        for r in range(cfg.max_rounds):
            row = self.one_round(envs, r, r > 0, cfg.first_updates if r == 0 else cfg.updates, t0, log)
            rounds.append(row)
            if r > 0:
                if row["returns"][0] > best + cfg.min_gain:
                    best, since_best = row["returns"][0], 0
                else:
                    since_best += 1
                if r >= cfg.min_rounds and since_best >= cfg.patience:
                    reason = "converged"
                    break
            cut = self._cut(t0, max_seconds, interrupted)
            if cut:
                reason = cut
                break
        return {"rounds": rounds, "stopped_by": reason, "best_student_return": best,
                "wall_s": time.perf_counter() - t0}

    def fine_tune(self, envs: list[FishEnv], rounds: int, max_seconds: float, log=None,
                  interrupted=lambda: False) -> dict:
        """`rounds` more student-driven rounds over envs (e.g. the training envs and the physics
        fish's), each followed by `updates` gradient steps on all labels so far; stops early at
        max_seconds or interrupted() after a round. Returns {"rounds", "stopped_by", "wall_s"}."""
        t0 = time.perf_counter()
        rows, reason = [], "rounds"
        for r in range(rounds):
            rows.append(self.one_round(envs, r, True, self.cfg.updates, t0, log))
            cut = self._cut(t0, max_seconds, interrupted)
            if cut:
                reason = cut
                break
        return {"rounds": rows, "stopped_by": reason, "wall_s": time.perf_counter() - t0}
