"""Marker-less mode on rendered frames: the silhouette against the empty tank, head told from tail,
the background model (ground truth from the renderer)."""

import math

import numpy as np

from koi.services.tracker.background import Background
from koi.services.tracker.markerless import MarkerlessDetector
from koi.services.tracker.pipeline import FrameTracker
from koi.services.tracker.render import Look, Renderer, default_calibration

# a look the detector was not tuned on (the development runs used seed 7 and Look's defaults)
LOOK = Look(lighting=0.35, ripples=24.0, glare_spots=3, glare=150.0, noise=6.0, blur=1.0)


def empty_tank(ren, t=0.0):
    return ren.render(0, 0, 0, t=t, fish=False)


def detections(cal, seed, markers, n=60, bend=0.3, hint=False):
    """Errors (m, deg) of single-frame detections at random poses and bends; `hint`: give the
    detector the true position (a track's prediction) but never the heading."""
    ren = Renderer(cal, seed=seed, look=LOOK, markers=markers)
    det = MarkerlessDetector(cal, Background(empty_tank(ren, t=5.0)))
    rng = np.random.default_rng(seed)
    pos, yaw = [], []
    for i in range(n):
        x, y, a = rng.uniform(0.4, 2.6), rng.uniform(0.4, 1.6), rng.uniform(-math.pi, math.pi)
        joints = rng.uniform(-bend, bend, 3)
        d = det.detect(ren.render(x, y, a, joints, t=0.04 * i), (x, y) if hint else None)
        assert d is not None, i
        pos.append(math.hypot(d.x - x, d.y - y))
        yaw.append(abs(math.remainder(d.yaw - a, 2 * math.pi)))
    return np.array(pos), np.degrees(yaw)


def test_markerless_detection_is_within_stated_errors_and_tells_head_from_tail():
    """Stated: position median <= 3 mm, p95 <= 6 mm; heading median <= 1 deg, p95 <= 2.5 deg, at
    1280x720 with glare, ripples, noise and a tilted camera, the head found from the width profile
    alone (no track) on every frame, for a robot with and without markers."""
    cal = default_calibration((1280, 720), tilt=0.04)
    for markers, seed in ((False, 11), (True, 12)):
        pos, yaw = detections(cal, seed, markers)
        assert yaw.max() < 10, (markers, yaw)  # never the tail for the head
        assert np.median(pos) <= 0.003 and np.percentile(pos, 95) <= 0.006, (markers, pos)
        assert np.median(yaw) <= 1.0 and np.percentile(yaw, 95) <= 2.5, (markers, yaw)


def test_a_frame_without_a_fish_gives_nothing():
    cal = default_calibration()
    ren = Renderer(cal, seed=2, look=LOOK)
    det = MarkerlessDetector(cal, Background(empty_tank(ren)))
    assert det.detect(empty_tank(ren, t=1.0)) is None
    assert det.detect(empty_tank(ren, t=1.0), (1.5, 1.0)) is None


def test_the_track_and_the_motion_decide_head_from_tail():
    cal = default_calibration((640, 360))
    ren = Renderer(cal, seed=3, markers=False)
    det = MarkerlessDetector(cal, Background(empty_tank(ren)))
    img = ren.render(1.5, 1.0, 0.4, [0.1, 0.1, 0.1])
    assert abs(det.detect(img).yaw - 0.4) < 0.05
    # a track that says the other way: continuity keeps it (the tail's end taken for the head, its
    # bent axis for the head's), quality down since the width profile says otherwise
    d = det.detect(img, (1.5, 1.0), 0.4 + math.pi)
    assert abs(math.remainder(d.yaw - 0.4 - math.pi, 2 * math.pi)) < 0.5 and d.quality < 1
    # ... unless the fish is clearly moving the other way: fish swim head first
    v = (0.3 * math.cos(0.4), 0.3 * math.sin(0.4))
    d = det.detect(img, (1.5, 1.0), 0.4 + math.pi, v)
    assert abs(d.yaw - 0.4) < 0.05 and d.quality == 1.0


def test_the_background_is_learned_from_a_swimming_fish_and_follows_the_light():
    cal = default_calibration((640, 360))
    ren = Renderer(cal, seed=5, look=Look(ripples=0.0, glare_spots=0, noise=2.0))
    tracker = FrameTracker(cal, mode="markerless")
    truth, poses = [], []
    for i in range(175):  # 7 s at 25 fps, 0.3 m/s along a line
        t = 0.04 * i
        x, y = 0.5 + 0.3 * t, 1.0
        p = tracker.step(ren.render(x, y, 0.0, [0.0, 0.0, 0.0], t=t), t)
        truth.append((x, y))
        poses.append(p)
    bg = tracker.detector.background
    learning = 14 * 8 + 1  # 15 samples, every 8th frame (0.32 s apart, the first >= 0.3 s after the last)
    assert bg.ready and tracker.counters["background.learning"] == learning
    empty = empty_tank(ren).astype(int)
    assert np.percentile(np.abs(bg.image.astype(int) - empty), 99) < 8  # the fish is not in it
    assert all(p is None for p in poses[:learning])
    errs = [math.hypot(p.x - x, p.y - y) for p, (x, y) in zip(poses[learning:], truth[learning:])]
    assert len(errs) == 175 - learning and np.median(errs) < 0.006
    # following: one band of rows a grey level toward the frame, a box around the fish left alone
    b = Background(np.full((100, 40, 3), 100, np.uint8), bands=10)
    brighter = np.full((100, 40, 3), 180, np.uint8)
    for _ in range(10):
        b.follow(brighter, exclude=(0, 0, 10, 100))
    assert (b.image[:, 10:] == 101).all() and (b.image[:, :10] == 100).all()


def test_a_bad_mode_is_refused():
    import pytest

    with pytest.raises(ValueError, match="mode must be one of"):
        FrameTracker(default_calibration(), mode="sonar")
