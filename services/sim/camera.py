"""The simulated overhead camera: what a tracker would publish from the tank.

Pure: given true poses it returns what the camera reports. Noise is Gaussian and independent per
frame: position noise `pos_sigma` (m, on x and y each) and heading noise `yaw_sigma` (rad).
`latency` (s) is the time from exposure to publication; `drop` is the probability that a frame
of the 25 Hz stream is lost. In lockstep mode the pose that starts a step is always published
(with noise, without latency or drops) so the loop cannot stall. Published poses carry source
"camera-sim".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koi.services.angles import wrap_angle

FRAME_PERIOD = 0.04
"""Seconds between frames (25 Hz)."""
SOURCE = "camera-sim"


@dataclass(frozen=True)
class CameraSpec:
    pos_sigma: float = 0.0  # m
    yaw_sigma: float = 0.0  # rad
    latency: float = 0.0  # s
    drop: float = 0.0  # probability per frame of the 25 Hz stream

    def check(self) -> list[str]:
        p = []
        if self.pos_sigma < 0 or self.yaw_sigma < 0:
            p.append("camera noise must be >= 0")
        if not 0 <= self.latency < 1.0:
            p.append(f"camera latency must be in [0, 1) s, got {self.latency}")
        if not 0 <= self.drop < 1:
            p.append(f"camera drop rate must be in [0, 1), got {self.drop}")
        return p


PHYSICS_DEFAULT = CameraSpec(pos_sigma=0.003, yaw_sigma=0.02, latency=0.04, drop=0.02)
"""The physics engine's camera unless told otherwise (my estimates for an overhead camera over a
3 x 2 m tank, about 1.5 mm per pixel): 3 mm of position noise, 0.02 rad of heading noise (3 mm
on markers 0.2 m apart), one frame (0.04 s) of latency, 2 % of frames lost."""


class Camera:
    def __init__(self, spec: CameraSpec, seed: int | None = 0):
        self.spec = spec
        self.rng = np.random.default_rng(seed)

    def observe(self, x, y, yaw):
        """The camera's reading of true poses (arrays or floats): noisy x, y (m), yaw (rad, wrapped)."""
        s = self.spec
        shape = np.shape(x)
        nx, ny, nyaw = (self.rng.standard_normal(shape) for _ in range(3))
        ox = np.asarray(x) + s.pos_sigma * nx
        oy = np.asarray(y) + s.pos_sigma * ny
        oyaw = wrap_angle(np.asarray(yaw, dtype=np.float64) + s.yaw_sigma * nyaw)
        if shape == ():
            return float(ox), float(oy), float(oyaw)
        return ox, oy, oyaw

    def dropped(self) -> bool:
        """Whether the next frame of the 25 Hz stream is lost."""
        return bool(self.spec.drop > 0 and self.rng.random() < self.spec.drop)
