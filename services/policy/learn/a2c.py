"""The paper's actor-critic (section 3.4), batched over many fish.

Actor and critic each have one hidden layer of 20 units. Each update collects `rollout` steps
from every fish, then takes `minibatches` gradient steps (one by default), each on its own share
of those samples (shuffled, split as evenly as they go), on

    loss = -mean(log pi(a|s) A) + value_coef * mean(A^2) - entropy_coef * mean(H(pi(.|s)))
    A = r + gamma V(s') - V(s)

with V(s') = 0 where the run ended off the path or at the end of a curve, and bootstrapped where
it ended at the time limit (a time-out is not a terminal state), V from the critic as each step
finds it. With more gradient steps per update a few fish learn in about the episodes one fish
needs (one fish's update learns from one sample in its step; eight fish's, from eight in one step
unless split). Data-parallel across processes with torch.distributed (gradients averaged with
all_reduce, every step) when a process group is initialised.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from koi.services.policy.base import obs_delta
from koi.services.policy.learn.env import FishEnv
from koi.services.policy.learn.nets import adam
from koi.services.policy.learn.sampling import sample


@dataclass
class A2CConfig:
    """A2C's settings: the discount, learning rate, steps per fish per update, entropy bonus and
    gradient steps per update come from koi train (its DEFAULTS and flags: the one place they are
    chosen); `minibatches` above an update's sample count gives one sample per gradient step."""

    gamma: float
    lr: float
    rollout: int
    entropy_coef: float
    minibatches: int
    value_coef: float = 0.5
    max_grad_norm: float = 1.0


class A2C:
    def __init__(self, actor: nn.Module, critic: nn.Module, cfg: A2CConfig, device="cpu"):
        self.actor, self.critic, self.cfg = actor.to(device), critic.to(device), cfg
        self.params = list(actor.parameters()) + list(critic.parameters())
        self.optimizer = adam(self.params, cfg.lr)
        self.distributed = dist.is_available() and dist.is_initialized()

    def iteration(self, env: FishEnv, obs: torch.Tensor, on_finished) -> tuple[torch.Tensor, dict]:
        """Collect one rollout from `env` starting at `obs`, update, return (next obs, the losses of
        its last gradient step).

        on_finished(rewards) is called once per step with that step's finished-episode rewards in
        env-index order (an empty list when none finished)."""
        cfg = self.cfg
        O, A, R, T, F = [], [], [], [], []
        with torch.no_grad():
            for _ in range(cfg.rollout):
                a = sample(torch.softmax(self.actor(obs.float()), dim=-1))
                nxt, r, done, info = env.step(a)
                O.append(obs)
                A.append(a)
                R.append(r)
                T.append(done & ~info["time_out"])
                F.append(info["final_obs"])
                on_finished(info["episode_reward"][done].tolist())
                obs = nxt
            O, F = torch.cat(O).float(), torch.cat(F).float()
            A, R, T = torch.cat(A), torch.cat(R).float(), torch.cat(T)
        if min(cfg.minibatches, O.shape[0]) == 1:  # one step, no shuffle: the random stream stays as it was
            shares = [slice(None)]
        else:
            shares = torch.randperm(O.shape[0], device=O.device).chunk(cfg.minibatches)
        for i in shares:
            losses = self._update(O[i], A[i], R[i], T[i], F[i])
        return obs, losses

    def _update(self, O, A, R, T, F) -> dict:
        """One gradient step on samples: observations, actions, rewards, terminal flags and next
        observations, each [B, ...]. Returns its losses."""
        cfg = self.cfg
        with torch.no_grad():
            target = R + cfg.gamma * self.critic(F) * (~T).float()
        v = self.critic(O)
        adv = (target - v).detach()
        logp_all = torch.log_softmax(self.actor(O), dim=-1)
        logp = logp_all.gather(1, A[:, None])[:, 0]
        entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
        policy_loss = -(logp * adv).mean()
        value_loss = ((target - v) ** 2).mean()
        loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
        self.optimizer.zero_grad()
        loss.backward()
        if self.distributed:
            world = dist.get_world_size()
            for p in self.params:
                if p.grad is not None:
                    dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
                    p.grad /= world
        nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
        self.optimizer.step()
        return {"policy": policy_loss.item(), "value": value_loss.item(), "entropy": entropy.item()}


OUTPUT_GAIN = 0.01
"""The actor's output layer starts at this share of torch's default initial weights, bias zero."""


def uniform_start(actor: nn.Module) -> None:
    """Start the actor near the uniform policy: its output layer's weights scaled by OUTPUT_GAIN,
    its bias zero (in place). With torch's default start, 1 seed in 5 at 16 and at 256 fish
    collapsed within a few hundred episodes onto one turning action (the fish circles, mean reward
    0.49) and never reached the bar; with this start none of those did (README "Measured")."""
    with torch.no_grad():
        actor.mlp[-1].weight.mul_(OUTPUT_GAIN)
        actor.mlp[-1].bias.zero_()


def greedy_eval(actor: nn.Module, env: FishEnv) -> float:
    """Mean episode reward of the greedy policy over one fresh episode of each of env's fish."""
    obs = env.reset()
    prev = obs
    result = torch.full((env.n,), float("nan"), device=env.device)  # the env's device: its `done` indexes it
    with torch.no_grad():
        for _ in range(env.cfg.k_max + 1):
            a = torch.argmax(actor(obs.float(), env.last_actions(), obs_delta(obs, prev).float(), env.ends_ahead()),
                             dim=-1)
            new, _, done, info = env.step(a)
            prev, obs = torch.where(done[:, None], new, obs), new
            first = done & torch.isnan(result)
            result[first] = info["episode_reward"][first].float()
            if not bool(torch.isnan(result).any()):
                break
    return float(result.mean())

