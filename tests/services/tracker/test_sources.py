"""Frame sources: a V4L2 camera through a fake capture, a file, and what a bad source says."""

import numpy as np
import pytest

import cv2
from koi.services.tracker.sources import Source, SourceError


class FakeCapture:
    """Stands in for cv2.VideoCapture on a V4L2 device: records how it was opened, gives frames,
    then fails `fail` reads (the camera unplugged), then gives frames again."""

    opened = []

    def __init__(self, index, api=None, fail_after=3, fail=2):
        FakeCapture.opened.append((index, api))
        self.n, self.fail_after, self.fail = 0, fail_after, fail

    def isOpened(self):
        return True

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else 0.0

    def read(self):
        self.n += 1
        if self.fail_after < self.n <= self.fail_after + self.fail:
            return False, None
        return True, np.full((4, 4, 3), self.n, np.uint8)

    def release(self):
        pass


def test_a_v4l2_device_opens_by_index_with_the_v4l2_backend_and_a_dropout_is_not_an_end():
    FakeCapture.opened.clear()
    src = Source("/dev/video3", capture=FakeCapture)
    assert src.kind == "device" and src.live and FakeCapture.opened == [(3, cv2.CAP_V4L2)]
    assert src.fps == 30.0
    frames = [src.read()[0] for _ in range(6)]
    assert [f is not None for f in frames] == [True, True, True, False, False, True]
    assert not src.ended  # a live source that delivers nothing is retried, not finished
    assert src.reopen() and FakeCapture.opened[-1] == (3, cv2.CAP_V4L2)
    Source("2", capture=FakeCapture)
    assert FakeCapture.opened[-1] == (2, cv2.CAP_V4L2)


def test_a_missing_source_says_what_it_is():
    with pytest.raises(SourceError, match="no such file"):
        Source("/nonexistent/video.avi")
    with pytest.raises(SourceError, match="cannot open"):
        Source("/dev/video97")


def test_a_video_file_plays_at_its_rate_and_ends(tmp_path):
    path = str(tmp_path / "v.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (64, 48))
    for i in range(10):
        w.write(np.full((48, 64, 3), 20 * i, np.uint8))
    w.release()
    src = Source(path)
    assert src.kind == "file" and src.fps == 50.0
    stamps = []
    while True:
        f, t = src.read()
        if f is None:
            break
        stamps.append(t)
    assert src.ended and len(stamps) == 10
    np.testing.assert_allclose(np.diff(stamps), 0.02, atol=1e-6)  # capture times at the file's rate
