"""The track: detections in, filtered poses out, one per frame (pure; OpenCV's Kalman filter).

A constant-velocity Kalman filter (cv2.KalmanFilter) on (x, y, vx, vy) and another on
(yaw, yaw rate), the heading's innovation wrapped to (-pi, pi]. Each frame, at its capture time:
predict to that time; with a detection, correct and publish the corrected state (quality = the
detection's); without one, publish the prediction while the last detection is less than
`bridge_s` old (quality falling linearly from 0.9 toward 0 over the bridge), then the track is
lost and frames give None until a detection starts it again. A detection more than `jump_m`
(0.25 m) from the prediction also starts a new track (the fish was carried to a new start:
filtering across the jump would smear it). The published pose is the filtered
state at the frame's own time: no lag beyond the filter's smoothing (README: measured).

Process noise: a white acceleration of `accel` m/s^2 (the head sways with the tail beat) and a
white yaw acceleration of `yaw_accel` rad/s^2; measurement noise `pos_sigma` m and `yaw_sigma` rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from koi.services.angles import wrap_angle
from koi.services.tracker.detect import Detection


@dataclass
class TrackedPose:
    t: float  # s, the frame's capture time
    x: float  # m
    y: float
    yaw: float  # rad, wrapped
    vx: float  # m/s
    vy: float
    quality: float  # in [0, 1]; below 1 when bridged or the detection was partial
    measured: bool


def _cv_filter(meas_sigma: float) -> cv2.KalmanFilter:
    """A 1-D constant-velocity filter: state (value, rate), measuring the value."""
    k = cv2.KalmanFilter(2, 1, 0, cv2.CV_64F)
    k.measurementMatrix = np.array([[1.0, 0.0]])
    k.measurementNoiseCov = np.array([[meas_sigma**2]])
    return k


class Track:
    def __init__(self, bridge_s: float = 0.5, accel: float = 3.0, yaw_accel: float = 40.0, pos_sigma: float = 0.002,
                 yaw_sigma: float = 0.01, jump_m: float = 0.25):
        self.bridge_s = bridge_s
        self.jump_m = jump_m
        self.accel, self.yaw_accel = accel, yaw_accel
        self.pos_sigma, self.yaw_sigma = pos_sigma, yaw_sigma
        self.kx = self.ky = self.kyaw = None
        self.t = None  # time of the filter's state
        self.t_meas = None  # time of the last detection
        self.lost = 0  # tracks lost
        self.acquired = 0  # tracks started (the first included)

    @property
    def active(self) -> bool:
        return self.kx is not None

    def _start(self, t: float, d: Detection) -> None:
        self.kx, self.ky, self.kyaw = (_cv_filter(s) for s in (self.pos_sigma, self.pos_sigma, self.yaw_sigma))
        for k, z, rate_var in ((self.kx, d.x, 1.0), (self.ky, d.y, 1.0), (self.kyaw, d.yaw, 4.0)):
            k.statePost = np.array([[z], [0.0]])
            k.errorCovPost = np.diag([float(k.measurementNoiseCov[0, 0]), rate_var])
        self.t = self.t_meas = t
        self.acquired += 1

    def _predict(self, t: float) -> None:
        dt = max(0.0, t - self.t)
        F = np.array([[1.0, dt], [0.0, 1.0]])
        for k, a in ((self.kx, self.accel), (self.ky, self.accel), (self.kyaw, self.yaw_accel)):
            q = a**2
            k.transitionMatrix = F
            k.processNoiseCov = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
            k.predict()
        self.t = t

    def predicted_xy(self, t: float):
        """Where the fish should be at t (m), for the detector's window; None without a track."""
        if not self.active:
            return None
        dt = max(0.0, t - self.t)
        return (float(self.kx.statePost[0, 0] + dt * self.kx.statePost[1, 0]),
                float(self.ky.statePost[0, 0] + dt * self.ky.statePost[1, 0]))

    def velocity(self) -> tuple[float, float] | None:
        """The track's velocity (m/s), None without a track."""
        if not self.active:
            return None
        return (float(self.kx.statePost[1, 0]), float(self.ky.statePost[1, 0]))

    def heading(self) -> float | None:
        return None if not self.active else float(wrap_angle(float(self.kyaw.statePost[0, 0])))

    def update(self, t: float, d: Detection | None) -> TrackedPose | None:
        """The pose at frame time t (s) given that frame's detection (or None)."""
        if not self.active:
            if d is None:
                return None
            self._start(t, d)
            return self._pose(d.quality, True)
        self._predict(t)
        if d is not None and np.hypot(d.x - float(self.kx.statePre[0, 0]), d.y - float(self.ky.statePre[0, 0])) > self.jump_m:
            # far from where the track says: the fish was carried (a new run's start), not swimming
            self.lost += 1
            self._start(t, d)
            return self._pose(d.quality, True)
        if d is not None:
            self.kx.correct(np.array([[d.x]]))
            self.ky.correct(np.array([[d.y]]))
            pred = float(self.kyaw.statePre[0, 0])
            self.kyaw.correct(np.array([[pred + float(wrap_angle(d.yaw - pred))]]))
            self.t_meas = t
            return self._pose(d.quality, True)
        age = t - self.t_meas
        if age > self.bridge_s:
            self.kx = self.ky = self.kyaw = None
            self.lost += 1
            return None
        # predict() leaves statePost at the old state: publish the prediction
        for k in (self.kx, self.ky, self.kyaw):
            k.statePost = k.statePre.copy()
            k.errorCovPost = k.errorCovPre.copy()
        return self._pose(0.9 * (1.0 - age / self.bridge_s), False)

    def _pose(self, quality: float, measured: bool) -> TrackedPose:
        sx, sy, sa = self.kx.statePost, self.ky.statePost, self.kyaw.statePost
        return TrackedPose(self.t, float(sx[0, 0]), float(sy[0, 0]), float(wrap_angle(float(sa[0, 0]))), float(sx[1, 0]),
                           float(sy[1, 0]), float(quality), measured)
