"""PPO from rsl-rl-lib on the batched environment.

`RslEnv` is the env behind rsl-rl's `VecEnv` interface: observations in a TensorDict group
"policy" (scaled by OBS_SCALE, so the actor's MLP is exactly PolicyNet's), one action per fish
(an index, from the categorical distribution in `categorical.py`), `time_outs` for time-limit
ends. `train_ppo` drives rsl-rl's OnPolicyRunner one iteration at a time so that the paper's stop
rule decides when training ends.

PPO runs in one process: rsl-rl's own multi-GPU mode (torchrun, NCCL, one GPU per process) is not
wired into Koi, and `koi train` refuses PPO under torchrun (data-parallel workers are A2C's).
"""

from __future__ import annotations

import contextlib
import io

import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from koi.services.policy.learn.env import FishEnv
from koi.services.policy.learn.nets import OBS_SCALE, PolicyNet, ValueNet, adam


class RslEnv(VecEnv):
    def __init__(self, env: FishEnv, on_finished):
        self.env = env
        self.on_finished = on_finished
        self.num_envs = env.n
        self.num_actions = 1
        self.max_episode_length = env.cfg.k_max
        self.device = env.device
        self.cfg = {"curve": env.cfg.curve, "n_envs": env.n}
        self.scale = torch.tensor(OBS_SCALE, dtype=torch.float32, device=env.device)

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.k

    @episode_length_buf.setter
    def episode_length_buf(self, value) -> None:
        pass  # runs start at k = 0: the surrogate's speed ramp depends on k

    def _td(self, obs) -> TensorDict:
        return TensorDict({"policy": obs.float() / self.scale}, batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._td(self.env.observations())

    def step(self, actions: torch.Tensor):
        m = actions[:, 0].round().long().clamp(0, 6)
        obs, r, done, info = self.env.step(m)
        self.on_finished(info["episode_reward"][done].tolist())
        return self._td(obs), r.float(), done.long(), {"time_outs": info["time_out"], "log": {}}


def ppo_config(hidden, lr: float, steps_per_env: int, entropy_coef: float, gamma: float,
               minibatches: int) -> dict:
    """The rsl-rl train_cfg Koi uses for PPO (the values: `PPO`'s, from koi train)."""
    net = {"class_name": "MLPModel", "hidden_dims": list(hidden), "activation": "tanh", "obs_normalization": False}
    return {
        "num_steps_per_env": steps_per_env, "save_interval": 10**9, "check_for_nan": True,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "algorithm": {"class_name": "PPO", "learning_rate": lr, "num_learning_epochs": 4, "num_mini_batches": minibatches,
                      "clip_param": 0.2, "gamma": gamma, "lam": 0.95, "entropy_coef": entropy_coef,
                      "desired_kl": 0.01, "schedule": "adaptive", "max_grad_norm": 1.0, "value_loss_coef": 1.0,
                      "use_clipped_value_loss": True},
        "actor": {**net, "distribution_cfg": {"class_name": "koi.services.policy.learn.categorical:CategoricalDistribution",
                                              "n_categories": 7}},
        "critic": dict(net),
    }


class PPO:
    """rsl-rl's runner with Koi's env, stepped one iteration at a time."""

    def __init__(self, env: FishEnv, on_finished, hidden, lr: float, steps_per_env: int, entropy_coef: float,
                 gamma: float, device: str, minibatches: int):
        """The hyperparameters come from koi train (its DEFAULTS and flags: the one place they are chosen)."""
        self.venv = RslEnv(env, on_finished)
        self.cfg = ppo_config(hidden, lr, steps_per_env, entropy_coef, gamma, minibatches)
        self.hidden = tuple(hidden)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the models; the trainer logs itself
            self.runner = OnPolicyRunner(self.venv, self.cfg, log_dir=None, device=str(device))
        alg = self.runner.alg
        # the same parameters in the same order, under Koi's Adam (fused: nets.adam); rsl-rl steps
        # and schedules whatever alg.optimizer holds
        alg.optimizer = adam([p for g in alg.optimizer.param_groups for p in g["params"]], lr)
        self.optimizer = alg.optimizer
        # rsl-rl returns its losses from update() and computes the KL for its adaptive schedule without
        # returning it: both are captured here, per iteration, for TensorBoard
        self._losses: dict = {}
        self._kl: list[float] = []
        update, kl_of = alg.update, alg.actor.get_kl_divergence

        def update_and_keep():
            self._losses = dict(update())
            return self._losses

        def kl_and_keep(*args, **kwargs):
            kl = kl_of(*args, **kwargs)
            self._kl.append(float(torch.mean(kl)))
            return kl

        alg.update = update_and_keep
        alg.actor.get_kl_divergence = kl_and_keep

    def iteration(self) -> dict:
        """One rsl-rl iteration (collect, update); returns its losses (`surrogate`, `value`), the
        policy's `entropy`, the mean `kl` between the old and new policy and the `learning_rate` after
        the adaptive schedule."""
        self._kl.clear()
        with contextlib.redirect_stdout(io.StringIO()) as out:
            self.runner.learn(1)
        self.last_log = out.getvalue()
        stats = {k: float(v) for k, v in self._losses.items()}
        if self._kl:
            stats["kl"] = sum(self._kl) / len(self._kl)
        stats["learning_rate"] = float(self.runner.alg.learning_rate)
        return stats

    def actor_net(self) -> PolicyNet:
        """The trained actor as a PolicyNet (same layers; the scaling moves into the net)."""
        net = PolicyNet(self.hidden, "tanh")
        net.mlp.load_state_dict(self.runner.alg.actor.mlp.state_dict())
        return net.eval()

    def critic_net(self) -> ValueNet:
        net = ValueNet(self.hidden, "tanh")
        net.mlp.load_state_dict(self.runner.alg.critic.mlp.state_dict())
        return net

    def load_actor_critic(self, actor_sd: dict, critic_sd: dict | None, optimizer_sd: dict | None = None) -> None:
        """Start from a Koi checkpoint's weights and, if saved, the optimizer's state (resume)."""
        mlp_sd = {k[len("mlp."):]: v for k, v in actor_sd.items() if k.startswith("mlp.")}
        self.runner.alg.actor.mlp.load_state_dict(mlp_sd)
        if critic_sd:
            self.runner.alg.critic.mlp.load_state_dict({k[len("mlp."):]: v for k, v in critic_sd.items() if k.startswith("mlp.")})
        if optimizer_sd:
            self.optimizer.load_state_dict(optimizer_sd)
            self.runner.alg.learning_rate = self.optimizer.param_groups[0]["lr"]
