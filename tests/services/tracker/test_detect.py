"""Marker-mode detection and the track on rendered frames (ground truth from the renderer)."""

import math

import numpy as np

from koi.services.tracker.detect import Detector
from koi.services.tracker.render import (HEAD_MARKER_FROM_NOSE, TAIL_MARKER_FROM_NOSE, Look, Renderer,
                                         default_calibration, point_at, spine)
from koi.services.tracker.track import Track

# a look the detector was not tuned on: other seed, stronger glare and noise, more tilt
LOOK = Look(lighting=0.35, ripples=24.0, glare_spots=3, glare=150.0, noise=6.0, blur=1.0)


def errors(cal, look, seed, n=60, bend=0.3):
    ren, det = Renderer(cal, seed=seed, look=look), Detector(cal)
    rng = np.random.default_rng(seed)
    pos, yaw, line = [], [], []
    for i in range(n):
        x, y, a = rng.uniform(0.35, 2.65), rng.uniform(0.35, 1.65), rng.uniform(-math.pi, math.pi)
        joints = rng.uniform(-bend, bend, 3)
        d = det.detect(ren.render(x, y, a, joints, t=0.04 * i), (x + rng.normal(0, 0.02), y + rng.normal(0, 0.02)))
        assert d is not None, i
        pos.append(math.hypot(d.x - x, d.y - y))
        yaw.append(abs(math.remainder(d.yaw - a, 2 * math.pi)))
        pts, ss, _ = spine(x, y, a, joints, cal.cog_behind_head_marker_m)
        h, t = point_at(pts, ss, HEAD_MARKER_FROM_NOSE), point_at(pts, ss, TAIL_MARKER_FROM_NOSE)
        line.append(abs(math.remainder(math.atan2(*(h - t)[::-1]) - a, 2 * math.pi)))
    return np.array(pos), np.degrees(yaw), np.degrees(line)


def test_detection_on_rendered_frames_is_within_stated_errors():
    """Stated: position median <= 3 mm, p95 <= 6 mm; heading median <= 1 deg, p95 <= 2.5 deg, at
    1280x720 with glare, ripples, noise and a tilted camera; and the head's axis from the outline
    beats the marker line, which the tail's bend turns off the head's axis."""
    cal = default_calibration((1280, 720), tilt=0.04)
    pos, yaw, line = errors(cal, LOOK, seed=11)
    assert np.median(pos) <= 0.003 and np.percentile(pos, 95) <= 0.006, pos
    assert np.median(yaw) <= 1.0 and np.percentile(yaw, 95) <= 2.5, yaw
    assert np.median(line) > 2 * np.median(yaw) and line.max() > 3.0


def test_a_frame_without_a_fish_gives_no_detection():
    cal = default_calibration()
    img = Renderer(cal, seed=2, look=LOOK).render(0, 0, 0, fish=False)
    assert Detector(cal).detect(img) is None
    assert Detector(cal).detect(img, (1.5, 1.0)) is None


def test_the_track_bridges_a_gap_loses_the_fish_after_the_bridge_and_picks_it_up_again():
    cal = default_calibration((640, 360))
    ren, det, track = Renderer(cal, seed=4), Detector(cal), Track(bridge_s=0.5)
    out = []
    for i in range(60):
        t = 0.04 * i
        x = 0.8 + 0.3 * t  # 0.3 m/s along +x
        visible = not (15 <= i < 35)  # hidden for 0.8 s
        img = ren.render(x, 1.0, 0.0, t=t, fish=visible)
        p = track.update(t, det.detect(img, track.predicted_xy(t), track.heading()))
        out.append((t, x, p))
    seen = [p for t, x, p in out[:15]]
    assert all(p is not None and p.quality == 1.0 for p in seen)
    bridged = [p for t, x, p in out[15:27] if p is not None]
    assert len(bridged) == 12 and all(0 < p.quality < 1 and not p.measured for p in bridged)
    # the bridge follows the motion (constant velocity): within 2 cm over the gap
    assert max(abs(p.x - x) for t, x, p in out[15:27] if p is not None) < 0.02
    assert all(p is None for t, x, p in out[28:35])
    assert track.lost == 1 and track.acquired == 2 or out[35][2] is not None
    assert out[35][2] is not None and track.acquired == 2
    # measured frames: the filter adds no lag at constant speed (error under 3 mm)
    assert max(abs(p.x - x) for t, x, p in out[40:]) < 0.003


def test_a_fish_carried_to_a_new_start_starts_a_new_track_instead_of_being_smeared():
    from koi.services.tracker.detect import Detection

    track = Track()
    for i in range(10):
        track.update(0.04 * i, Detection(1.0 + 0.01 * i, 1.0, 0.0, 1.0, (0, 0), None))
    p = track.update(0.44, Detection(0.3, 0.5, 1.0, 1.0, (0, 0), None))
    assert (p.x, p.y, p.yaw) == (0.3, 0.5, 1.0) and p.vx == 0.0 and track.acquired == 2 and track.lost == 1
