"""`gymnasium.make("koi/PathFollowing-v0")`: one surrogate fish on the training line.

Built from the services' single-fish code path (`SurrogateFish` for the motion, `Follower` for the
observation, reward and termination), so it is a reference for the batched `FishEnv`. Starts as
the paper's training protocol (NOTES.md): on the right of the line, d(0) ~ U(0, R_E),
alpha(0) ~ U(-pi/4, pi/4). `terminated` when the fish leaves the path (or reaches the end of a
curve), `truncated` at k_max. `options={"start": (x, y, yaw)}` starts from a given pose and
`options={"path": control_points}` follows another path.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from koi.services.guidance.task import K_MAX
from koi.services.guidance.follower import Follower
from koi.services.policy.learn.env import LINE, LINE_START_S
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.surrogate import SurrogateModel

ENV_ID = "koi/PathFollowing-v0"
OBS_LOW = np.array([0.0, 0.0, -4.0, -math.pi, -math.pi], dtype=np.float32)
"""Bounds of s_k = [t_a, v (m/s), d (m), alpha, beta (rad)]: |d| stays below the tank's diagonal."""
OBS_HIGH = np.array([1.0, 1.0, 4.0, math.pi, math.pi], dtype=np.float32)


class PathFollowingEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, model: SurrogateModel | None = None, k_max: int = K_MAX,
                 d0=(0.0, 0.643), alpha0=(-math.pi / 4, math.pi / 4)):
        self.model = model or SurrogateModel.default()
        self.k_max, self.d0, self.alpha0 = k_max, d0, alpha0
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = spaces.Discrete(7)
        self.fish = SurrogateFish(self.model)
        self.control_points = LINE
        self.follower = Follower(LINE, self.model.h, k_max, end_counts=False)
        self.run = 0

    def _obs(self, o) -> np.ndarray:
        return np.array([o.t_a, o.v, o.d, o.alpha, o.beta], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "path" in options:
            self.control_points = np.asarray(options["path"], dtype=np.float64)
            self.follower = Follower(self.control_points, self.model.h, self.k_max, end_counts=True)
        if "start" in options:
            x, y, yaw = options["start"]
        else:
            off = self.np_random.uniform(*self.d0)
            x, y = LINE[0, 0] + LINE_START_S, LINE[0, 1] - off
            yaw = self.np_random.uniform(*self.alpha0)
        self.run += 1
        self.fish.reset(self.run, x, y, yaw)
        self.last = self.follower.observe(self.run, 0, self.fish.x, self.fish.y, self.fish.yaw)
        return self._obs(self.last), {"x": self.fish.x, "y": self.fish.y, "yaw": self.fish.yaw}

    def step(self, action):
        self.fish.step(int(action))
        o = self.follower.observe(self.run, self.fish.k, self.fish.x, self.fish.y, self.fish.yaw)
        self.last = o
        truncated = o.reason == "time_limit"
        terminated = o.done and not truncated
        info = {"x": self.fish.x, "y": self.fish.y, "yaw": self.fish.yaw, "reason": o.reason}
        return self._obs(o), float(o.reward), terminated, truncated, info


def register() -> None:
    """Register koi/PathFollowing-v0 with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="koi.services.policy.learn.gym_env:PathFollowingEnv")


register()
