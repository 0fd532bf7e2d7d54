"""Marker mode: one frame to the fish's pose in the tank (pure: numpy and OpenCV, no I/O).

1. Where to look: a window around the predicted position (the filter's), else the whole frame at
   half resolution to find the fish, then the window around it.
2. The markers: pixels inside the calibration's HSV range of each (red wraps through H = 0),
   the largest blob of plausible size, its centroid.
3. The head's axis, from the image: the body is the silhouette darker than the floor around it
   (the mean over a 0.12 m window: glare and uneven light raise both), plus the head marker. Its
   pixels within 0.08 m of a point on the head's axis 0.07 m behind the head marker (which stays
   inside the rigid head: nose 0.025 m ahead of the marker, joint 1 0.175 m behind), mapped to
   tank metres, give the axis as their principal direction; the point is moved onto that axis
   and the fit repeated. The line from the head marker to the tail marker only picks the sign:
   it is off the head's axis by up to ~5 deg when the tail bends. An outline axis more than 25 deg
   off that line is not the head's (a wall's shadow, glare): the line is used, quality 0.5.
4. Position: the point `cog_behind_head_marker_m` behind the head marker on that axis.

`detect` returns a Detection or None (no head marker, or no silhouette around it); with the
tail marker missing (glare washes it out), the axis comes from the silhouette alone, its sign
from the previous heading or else from the body's bulk behind the head marker, and the quality
falls to 0.7.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from koi.services.angles import wrap_angle
from koi.services.tracker.calibration import Calibration

WINDOW_M = 0.32  # half side of the search window around the predicted position, m (the tail
# marker is 0.19 m behind the centre of gravity, the head marker 0.12 m ahead)
HEAD_DISK_M = 0.08  # radius of the head patch, m
HEAD_PATCH_BEHIND_M = 0.07  # the patch's centre behind the head marker, m
BODY_CONTRAST = 25  # the body: darker than the floor around it by this much (HSV value)
LOCAL_M = 0.12  # side of the window whose mean value is "the floor around it", m
MAX_OFF_LINE = math.radians(25)  # an outline axis this far off the marker line is not trusted


@dataclass
class Detection:
    x: float  # m, the calibration's point (the centre of gravity)
    y: float
    yaw: float  # rad, the head's heading
    quality: float  # 1: both markers and the head's silhouette
    head_px: tuple[float, float]
    tail_px: tuple[float, float] | None


def _mask(hsv, rng) -> np.ndarray:
    lo, hi = np.asarray(rng["hsv_lo"]), np.asarray(rng["hsv_hi"])
    if lo[0] <= hi[0]:
        return cv2.inRange(hsv, lo, hi)
    a = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]]))
    b = cv2.inRange(hsv, np.array([0, lo[1], lo[2]]), hi)
    return cv2.bitwise_or(a, b)


def largest_blob(stats, min_area: float, max_area: float) -> int | None:
    """The label of the largest connected component with an area in [min_area, max_area] px
    (`stats` from cv2.connectedComponentsWithStats; label 0, the background, never), or None."""
    best, best_area = None, 0
    for i in range(1, len(stats)):
        a = stats[i, cv2.CC_STAT_AREA]
        if min_area <= a <= max_area and a > best_area:
            best, best_area = i, a
    return best


def _blob(mask, min_area: float, max_area: float):
    """Centroid (u, v) of the largest blob with an area in [min_area, max_area] px, or None."""
    _, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    best = largest_blob(stats, min_area, max_area)
    return None if best is None else (float(cents[best][0]), float(cents[best][1]))


def window(shape, centre_px, half_px) -> tuple[int, int, int, int]:
    """The box (u0, v0, u1, v1) of +-half_px around centre_px (u, v), clipped to an image of `shape`."""
    h, w = shape[:2]
    u0, v0 = int(max(0, centre_px[0] - half_px)), int(max(0, centre_px[1] - half_px))
    u1, v1 = int(min(w, centre_px[0] + half_px)), int(min(h, centre_px[1] + half_px))
    return u0, v0, u1, v1


class Detector:
    """Marker-mode detector for one calibration (keeps the scale it needs)."""

    def __init__(self, cal: Calibration):
        self.cal = cal
        self.m_per_px = cal.metres_per_pixel()
        r_px = 0.016 / self.m_per_px
        self.marker_area = (0.15 * math.pi * r_px**2, 6.0 * math.pi * r_px**2 + 20)

    def find(self, frame) -> tuple[float, float] | None:
        """The head marker's pixel position searched over the whole frame (half resolution)."""
        small = cv2.resize(frame, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        lo, hi = self.marker_area
        p = _blob(_mask(hsv, self.cal.markers["head"]), lo / 4, hi / 4)
        return None if p is None else (2 * p[0] + 0.5, 2 * p[1] + 0.5)

    def detect(self, frame, predicted_xy=None, previous_yaw: float | None = None) -> Detection | None:
        """The pose in one BGR frame; `predicted_xy` (tank m) narrows the search."""
        cal = self.cal
        half = WINDOW_M / self.m_per_px
        if predicted_xy is not None:
            centre = cal.to_pixels(np.asarray(predicted_xy, dtype=np.float64))
        else:
            centre = self.find(frame)
            if centre is None:
                return None
        u0, v0, u1, v1 = window(frame.shape, centre, half)
        if u1 - u0 < 8 or v1 - v0 < 8:
            return None
        roi = frame[v0:v1, u0:u1]
        hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
        lo, hi = self.marker_area
        head_mask = _mask(hsv, cal.markers["head"])
        head = _blob(head_mask, lo, hi)
        if head is None:
            if predicted_xy is not None:  # not where it was expected: look everywhere
                return self.detect(frame, None, previous_yaw)
            return None
        tail_mask = _mask(hsv, cal.markers["tail"])
        tail = _blob(tail_mask, lo, hi)
        head_px = (head[0] + u0, head[1] + v0)
        tail_px = None if tail is None else (tail[0] + u0, tail[1] + v0)
        head_xy = cal.to_tank(np.array(head_px))
        guess = None
        if tail_px is not None:
            d = head_xy - cal.to_tank(np.array(tail_px))
            guess = math.atan2(d[1], d[0])
        elif previous_yaw is not None:
            guess = previous_yaw
        # the silhouette near the head only: a patch around the head marker
        r = (HEAD_PATCH_BEHIND_M + HEAD_DISK_M + 0.01) / self.m_per_px
        a0, b0 = int(max(0, head[0] - r)), int(max(0, head[1] - r))
        a1, b1 = int(min(u1 - u0, head[0] + r + 1)), int(min(v1 - v0, head[1] + r + 1))
        val = hsv[b0:b1, a0:a1, 2]
        k = max(3, int(LOCAL_M / self.m_per_px) | 1)
        floor = cv2.blur(val, (k, k), borderType=cv2.BORDER_REFLECT)
        body = (val.astype(np.int16) < floor.astype(np.int16) - BODY_CONTRAST) | (head_mask[b0:b1, a0:a1] > 0)
        vs, us = np.nonzero(body)
        if len(us) < 20:
            return None
        pts = cal.to_tank(np.stack([us + (u0 + a0) + 0.0, vs + (v0 + b0) + 0.0], -1))
        if guess is None:  # no tail marker, no track: the head points away from the body's bulk
            d = head_xy - pts.mean(0)
            guess = math.atan2(d[1], d[0])
        yaw = guess
        for _ in range(3):
            e = np.array([math.cos(yaw), math.sin(yaw)])
            c = head_xy - HEAD_PATCH_BEHIND_M * e
            near = pts[np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) <= HEAD_DISK_M]
            if len(near) < 20:
                return None
            q = near - near.mean(0)
            cov = q.T @ q
            w, v = np.linalg.eigh(cov)
            axis = v[:, 1]
            a = math.atan2(axis[1], axis[0])
            if abs(wrap_angle(a - guess)) > math.pi / 2:
                a = float(wrap_angle(a + math.pi))
            yaw = a
        quality = 1.0 if tail_px is not None else 0.7
        if tail_px is not None and abs(wrap_angle(yaw - guess)) > MAX_OFF_LINE:
            yaw, quality = guess, 0.5  # the outline is not the head's (glare, a wall): the marker line
        e = np.array([math.cos(yaw), math.sin(yaw)])
        p = head_xy - cal.cog_behind_head_marker_m * e
        return Detection(float(p[0]), float(p[1]), float(yaw), quality, head_px, tail_px)
