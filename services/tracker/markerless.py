"""Marker-less mode: the fish's silhouette against the empty tank to its pose (pure: numpy, OpenCV).

1. The background model (`koi.services.tracker.background`): given or learned; nothing is
   reported until it is ready.
2. Where to look: a window around the predicted position (the filter's), else the whole frame
   shrunk to about 6 mm per pixel, the largest plausible blob, and the window around it.
3. The silhouette: pixels whose largest channel difference from the background exceeds
   `THRESHOLD` grey levels (the body is darker than the floor; markers, if the robot has them,
   differ in colour), opened with a 3 x 3 square, the largest blob of a fish's area.
4. Head or tail, by the width profile: the body's extent across its axis, along it; the
   narrowest part away from the ends is the peduncle (the neck in front of the caudal fin), near
   the tail, while the rigid head (battery and electronics) is wide; the end of the body axis
   farther from the neck is the head. With a track, its heading
   decides instead (continuity), and its motion overrides both when the fish has been moving
   clearly backwards along the chosen axis (fish swim head first).
5. The head's axis: the principal direction of the silhouette 0.015-0.17 m behind the nose
   (the rigid head; joint 1 sits 0.2 m behind it), refitted three times as the nose and the slab
   move with the axis. The body behind bends with the tail beat and is not used.
6. Position: the calibration's `cog_behind_nose_m` (head marker behind the nose plus centre of
   gravity behind the head marker) behind the nose, on the head's axis.

Quality: 1 when the width profile agrees with the chosen head, 0.8 when only the track or the
motion says which end is the head.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from koi.services.angles import wrap_angle
from koi.services.tracker.background import Background
from koi.services.tracker.calibration import Calibration
from koi.services.tracker.detect import Detection, largest_blob, window

THRESHOLD = 40  # grey levels: the silhouette's least channel difference from the background
AREA_M2 = (0.006, 0.045)  # a fish's silhouette area, m^2 (the robot's is about 0.016)
WINDOW_M = 0.36  # half side of the window around the predicted centre of gravity, m (the fin
# tip is 0.3 m behind it)
HEAD_SLAB_M = (0.015, 0.17)  # the part of the head the axis is fitted to, m behind the nose
SLAB_HALF_WIDTH_M = 0.04  # and its half width about the axis, m
NOSE_HALF_WIDTH_M = 0.008  # the nose: the front-most point within this of the axis, m
HEAD_END_MARGIN_M = 0.05  # the neck this much nearer one end: the width profile decides
NECK_FROM_END_M = 0.03  # the neck is looked for this far from both ends of the body, m
FIND_M_PER_PX = 0.006  # the whole-frame search's pixel size, m (the body is 0.04-0.05 m wide)
BACKWARDS_SPEED = 0.08  # m/s: moving this fast against the chosen heading flips it


class MarkerlessDetector:
    def __init__(self, cal: Calibration, background: Background | None = None):
        self.cal = cal
        self.background = background or Background()
        self.m_per_px = cal.metres_per_pixel()
        px_area = self.m_per_px**2
        self.area_px = (AREA_M2[0] / px_area, AREA_M2[1] / px_area)
        self.last_box: tuple[int, int, int, int] | None = None
        self._kernel = np.ones((3, 3), np.uint8)

    def _diff(self, frame, bg) -> tuple[np.ndarray, np.ndarray]:
        """The difference's magnitude (the largest channel's, grey levels) and the silhouette mask."""
        d = cv2.absdiff(frame, bg)
        m = cv2.max(cv2.max(d[..., 0], d[..., 1]), d[..., 2])
        mask = cv2.threshold(m, THRESHOLD, 255, cv2.THRESH_BINARY)[1]
        return m, cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)

    def find(self, frame) -> tuple[float, float] | None:
        """The centre (u, v) of the largest fish-sized blob, searched over the whole frame shrunk
        to about `FIND_M_PER_PX` per pixel (the body stays a few pixels wide)."""
        f = max(1, int(FIND_M_PER_PX / self.m_per_px))
        if f > 1:
            small = cv2.resize(frame, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA)
            bg = cv2.resize(self.background.image, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_AREA)
        else:
            small, bg = frame, self.background.image
        _, mask = self._diff(small, bg)
        _, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        best = largest_blob(stats, self.area_px[0] / f**2, self.area_px[1] / f**2)
        return None if best is None else (f * cents[best][0] + (f - 1) / 2, f * cents[best][1] + (f - 1) / 2)

    def detect(self, frame, predicted_xy=None, previous_yaw: float | None = None, velocity=None,
               t: float = 0.0) -> Detection | None:
        """The pose in one BGR frame captured at t (s); `predicted_xy` (tank m) narrows the search,
        `previous_yaw` (rad) and `velocity` (m/s, tank) tell the head from the tail."""
        bg = self.background
        if not bg.ready:
            bg.learn(frame, t)
            return None
        d = self._detect(frame, predicted_xy, previous_yaw, velocity)
        bg.follow(frame, self.last_box)
        return d

    def _silhouette(self, frame, centre):
        """The fish in the window around `centre` (px): (its blob mask, the difference's magnitude,
        the window's u0, v0) or None; and the window (u0, v0, u1, v1)."""
        u0, v0, u1, v1 = box = window(frame.shape, centre, WINDOW_M / self.m_per_px)
        if u1 - u0 < 8 or v1 - v0 < 8:
            return None, box
        magnitude, mask = self._diff(frame[v0:v1, u0:u1], self.background.image[v0:v1, u0:u1])
        _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        best = largest_blob(stats, *self.area_px)
        if best is None:
            return None, box
        return ((labels == best).astype(np.uint8), magnitude, u0, v0), box

    @staticmethod
    def _head_end(s, lat) -> tuple[float, bool]:
        """Which end of the body axis is the head (+1: the +s end, -1: the other), from the
        width profile: the body's extent across the axis in 0.01 m bins along it; the narrowest
        bin away from the ends is the peduncle, near the tail. Also whether the profile is clear
        (the neck at least `HEAD_END_MARGIN_M` nearer one end). Extents, not pixel counts: glare
        can hollow the silhouette but rarely its outline."""
        lo, hi = s.min(), s.max()
        edges = np.arange(lo, hi + 0.01, 0.01)
        k = np.clip(((s - lo) / 0.01).astype(int), 0, len(edges) - 1)
        top = np.full(len(edges), -np.inf)
        bot = np.full(len(edges), np.inf)
        np.maximum.at(top, k, lat)
        np.minimum.at(bot, k, lat)
        width = top - bot
        centre = edges + 0.005
        inner = (centre - lo >= NECK_FROM_END_M) & (hi - centre >= NECK_FROM_END_M) & np.isfinite(width)
        if not inner.any():
            return 1.0, False
        j = np.flatnonzero(inner)[np.argmin(width[inner])]
        to_lo, to_hi = centre[j] - lo, hi - centre[j]
        return (1.0 if to_hi > to_lo else -1.0), abs(to_hi - to_lo) >= HEAD_END_MARGIN_M

    def _edge(self, magnitude, front, e, u0: int, v0: int) -> float:
        """The nose's position along e (m): where the difference from the background, along the
        axis through the front-most silhouette pixel `front` (m), in the window's `magnitude`
        image at (u0, v0), falls to half its level inside
        the head (sub-pixel, whatever the contrast and the threshold); the pixel itself when the
        profile has no clear edge."""
        n = np.array([-e[1], e[0]])
        offs = np.arange(-0.03, 0.02 + 1e-9, 0.0005)
        lats = (-0.004, 0.0, 0.004)
        pts = front + offs[:, None, None] * e + np.array(lats)[None, :, None] * n  # [o, lat, 2]
        px = self.cal.to_pixels(pts.reshape(-1, 2)) - (u0, v0)
        mag = magnitude.astype(np.float32)
        prof = cv2.remap(mag, px[:, 0:1].astype(np.float32), px[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(len(offs), len(lats)).mean(1)
        inner = float(np.median(prof[offs <= -0.015]))
        half = inner / 2
        if inner < 1.5 * THRESHOLD:
            return float(front @ e)
        above = prof >= half
        k = np.flatnonzero(above[:-1] & ~above[1:])  # inside -> outside
        if len(k) == 0:
            return float(front @ e)
        j = k[np.argmin(np.abs(offs[k]))]
        o = offs[j] + (prof[j] - half) / (prof[j] - prof[j + 1]) * (offs[j + 1] - offs[j])
        return float(front @ e + o)

    def _detect(self, frame, predicted_xy, previous_yaw, velocity) -> Detection | None:
        cal = self.cal
        self.last_box = None
        if predicted_xy is not None:
            centre = cal.to_pixels(np.asarray(predicted_xy, dtype=np.float64))
        else:
            centre = self.find(frame)
            if centre is None:
                return None
        sil, box = self._silhouette(frame, centre)
        if sil is None and predicted_xy is not None:  # not where it was expected: look everywhere
            centre = self.find(frame)
            if centre is None:
                return None
            sil, box = self._silhouette(frame, centre)
        if sil is None:
            return None
        blob, magnitude, u0, v0 = sil
        vs, us = np.nonzero(blob)
        h, w = blob.shape
        # a blob cut by the window's edge (the window was off-centre): once more around the blob
        if (us.min() == 0 and u0 > 0) or (vs.min() == 0 and v0 > 0) or \
                (us.max() == w - 1 and u0 + w < frame.shape[1]) or (vs.max() == h - 1 and v0 + h < frame.shape[0]):
            sil, box = self._silhouette(frame, (u0 + us.mean(), v0 + vs.mean()))
            if sil is None:
                return None
            blob, magnitude, u0, v0 = sil
            vs, us = np.nonzero(blob)
        self.last_box = box
        pts = cal.to_tank(np.stack([us + u0 + 0.0, vs + v0 + 0.0], -1))
        # the body's axis and its two ends
        mean = pts.mean(0)
        q = pts - mean
        _, vec = np.linalg.eigh(q.T @ q)
        e = vec[:, 1]
        width_says, width_sure = self._head_end(q @ e, q @ np.array([-e[1], e[0]]))
        sign = width_says
        if previous_yaw is not None:
            sign = 1.0 if math.cos(math.atan2(e[1], e[0]) - previous_yaw) >= 0 else -1.0
        if velocity is not None:
            v = np.asarray(velocity, dtype=np.float64)
            if float(np.hypot(*v)) > BACKWARDS_SPEED and float(v @ (sign * e)) < -0.5 * float(np.hypot(*v)):
                sign = -sign  # swimming tail first: the head is the other end
        e = sign * e
        quality = 1.0 if (sign == width_says or not width_sure) else 0.8
        # the head's axis from the rigid head alone
        n = np.array([-e[1], e[0]])
        for _ in range(3):
            s, lat = pts @ e, pts @ n
            nose = s[np.abs(lat - np.median(lat[s >= s.max() - HEAD_SLAB_M[1]])) <= NOSE_HALF_WIDTH_M].max()
            back = nose - s
            slab = (back >= HEAD_SLAB_M[0]) & (back <= HEAD_SLAB_M[1])
            if slab.sum() < 20:
                return None
            lat0 = np.median(lat[slab])
            slab &= np.abs(lat - lat0) <= SLAB_HALF_WIDTH_M
            head = pts[slab]
            c = head.mean(0)
            qh = head - c
            _, vec = np.linalg.eigh(qh.T @ qh)
            a = vec[:, 1] if vec[:, 1] @ e >= 0 else -vec[:, 1]
            e = a / np.hypot(*a)
            n = np.array([-e[1], e[0]])
        s, lat = pts @ e, pts @ n
        near = np.abs(lat - c @ n) <= NOSE_HALF_WIDTH_M
        if not near.any():
            return None
        nose = self._edge(magnitude, c + (s[near].max() - c @ e) * e, e, u0, v0)
        p = c + (nose - cal.cog_behind_nose_m - c @ e) * e
        yaw = float(wrap_angle(math.atan2(e[1], e[0])))
        nose_px = tuple(float(v) for v in cal.to_pixels(c + (nose - c @ e) * e))
        return Detection(float(p[0]), float(p[1]), yaw, quality, nose_px, None)
