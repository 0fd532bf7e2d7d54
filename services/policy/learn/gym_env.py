"""`gymnasium.make("koi/PathFollowing-v0")`: one surrogate fish on the training line, and
`gymnasium.make_vec("koi/PathFollowing-v0", num_envs=N, vectorization_mode="vector_entry_point")`:
N fish in the batched torch environment (`FishEnv`).

The single fish is built from the services' single-fish code path (`SurrogateFish` for the motion,
`Follower` for the observation, reward and termination), so it is a reference for the batched
`FishEnv`. Starts as the paper's training protocol (NOTES.md): on the right of the line, d(0) ~
U(0, R_E), alpha(0) ~ U(-pi/4, pi/4). `terminated` when the fish leaves the path (or reaches the end
of a curve), `truncated` at k_max. Reset options, for that reset only:
`options={"path": control_points}` follows another path, starting near its start point as the
curve generator's starts do (`curves.start_near`); `options={"start": (x, y, yaw)}` starts from a
given pose (on the line or on the given path). A plain reset goes back to the training line.

The registration carries `max_episode_steps` (k_max = 100) and `reward_threshold` 0.94: the
paper's bar, which applies to an episode's mean step reward (what `koi train` averages over the
last 50 episodes), not to the sum Gymnasium's wrappers report. `render_mode="rgb_array"` draws the
tank, the path and the fish's track as an RGB array (the drawing of `koi up`'s episode plots).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from koi.services.guidance.curves import start_near
from koi.services.guidance.follower import Follower
from koi.services.guidance.task import K_MAX
from koi.services.policy.learn.env import LINE, LINE_START_S
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.surrogate import SurrogateModel

ENV_ID = "koi/PathFollowing-v0"
REWARD_THRESHOLD = 0.94
"""The paper's bar on the mean step reward of an episode (NOTES.md)."""
OBS_LOW = np.array([0.0, 0.0, -4.0, -math.pi, -math.pi], dtype=np.float32)
"""Bounds of s_k = [t_a, v (m/s), d (m), alpha, beta (rad)]: |d| stays below the tank's diagonal."""
OBS_HIGH = np.array([1.0, 1.0, 4.0, math.pi, math.pi], dtype=np.float32)


class PathFollowingEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, model: SurrogateModel | None = None, k_max: int = K_MAX,
                 d0=(0.0, 0.643), alpha0=(-math.pi / 4, math.pi / 4), render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: choose from {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.model = model or SurrogateModel.default()
        self.k_max, self.d0, self.alpha0 = k_max, d0, alpha0
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = spaces.Discrete(7)
        self.fish = SurrogateFish(self.model)
        self._line = Follower(LINE, self.model.h, k_max, end_counts=False)
        self.control_points, self.follower = LINE, self._line
        self.run = 0
        self.track: list[tuple[float, float]] = []
        self.start = (0.0, 0.0, 0.0)

    def _obs(self, o) -> np.ndarray:
        return np.array([o.t_a, o.v, o.d, o.alpha, o.beta], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "path" in options:
            self.control_points = np.asarray(options["path"], dtype=np.float64)
            self.follower = Follower(self.control_points, self.model.h, self.k_max, end_counts=True)
        else:
            self.control_points, self.follower = LINE, self._line
        if "start" in options:
            x, y, yaw = (float(v) for v in options["start"])
        elif "path" in options:
            x, y, yaw = start_near(self.np_random, self.control_points)
        else:
            off = self.np_random.uniform(*self.d0)
            x, y = LINE[0, 0] + LINE_START_S, LINE[0, 1] - off
            yaw = self.np_random.uniform(*self.alpha0)
        self.run += 1
        self.fish.reset(self.run, x, y, yaw)
        self.start = (self.fish.x, self.fish.y, self.fish.yaw)
        self.track = [(self.fish.x, self.fish.y)]
        self.last = self.follower.observe(self.run, 0, self.fish.x, self.fish.y, self.fish.yaw)
        return self._obs(self.last), {"x": self.fish.x, "y": self.fish.y, "yaw": self.fish.yaw}

    def step(self, action):
        self.fish.step(int(action))
        o = self.follower.observe(self.run, self.fish.k, self.fish.x, self.fish.y, self.fish.yaw)
        self.last = o
        self.track.append((self.fish.x, self.fish.y))
        truncated = o.reason == "time_limit"
        terminated = o.done and not truncated
        info = {"x": self.fish.x, "y": self.fish.y, "yaw": self.fish.yaw, "reason": o.reason}
        return self._obs(o), float(o.reward), terminated, truncated, info

    def render(self):
        """rgb_array: uint8 [height, width, 3] of the tank, the path, the track and the fish."""
        if self.render_mode != "rgb_array":
            return None
        from koi.services.up.plots import render_rgb

        xs, ys = zip(*self.track) if self.track else ((), ())
        return render_rgb(self.control_points, xs, ys, self.start, (self.fish.x, self.fish.y, self.fish.yaw),
                          title=f"run {self.run}, step {self.fish.k}")


class PathFollowingVectorEnv(VectorEnv):
    """N fish of the batched torch environment behind Gymnasium's VectorEnv contract.

    Arrays in and out are numpy (float32 observations [N, 5], int actions [N]); the stepping runs in
    torch on `device`. Runs that end are reset in the same step (`AutoresetMode.SAME_STEP`): the
    returned observation is the new run's, the last one is `info["final_obs"]` where
    `info["_final_obs"]` is true. Keyword arguments go to `EnvConfig` (curve, obs_noise, ...)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = K_MAX, device: str = "cpu", **cfg):
        from koi.services.policy.learn.env import EnvConfig, FishEnv

        self.num_envs = int(num_envs)
        self._cfg = dict(n_envs=self.num_envs, k_max=int(max_episode_steps), device=device, **cfg)
        self.env = FishEnv(EnvConfig(**self._cfg))
        self.single_observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.single_action_space = spaces.Discrete(7)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.env.seed(int(seed))
            self._np_random, _ = gym.utils.seeding.np_random(seed)
        obs = self.env.reset()
        return obs.cpu().numpy().astype(np.float32), {}

    def step(self, actions):
        import torch

        m = torch.as_tensor(np.asarray(actions), dtype=torch.int64, device=self.env.device)
        obs, reward, done, info = self.env.step(m)
        time_out = info["time_out"]
        out = {"_final_obs": done.cpu().numpy(), "final_obs": info["final_obs"].cpu().numpy().astype(np.float32),
               "episode_reward": info["episode_reward"].cpu().numpy()}
        return (obs.cpu().numpy().astype(np.float32), reward.cpu().numpy().astype(np.float64),
                (done & ~time_out).cpu().numpy(), time_out.cpu().numpy(), out)


def register() -> None:
    """Register koi/PathFollowing-v0 with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="koi.services.policy.learn.gym_env:PathFollowingEnv",
                     vector_entry_point="koi.services.policy.learn.gym_env:PathFollowingVectorEnv",
                     max_episode_steps=K_MAX, reward_threshold=REWARD_THRESHOLD)


register()
