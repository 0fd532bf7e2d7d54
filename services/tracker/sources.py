"""Where frames come from: a V4L2 camera, a video file, or a stream OpenCV opens.

`open_source(spec)`: `/dev/videoN` or a bare index N is a V4L2 camera; an existing path is a
video file (frames paced at the file's rate when `realtime`); `rtsp://`, `http(s)://` and other
URLs are streams. A source that cannot be opened raises SourceError naming it. `Source.read()`
gives (frame or None, capture time): None when a live source delivered nothing (the caller
retries with `reopen()` and a backoff) or a file ended (`ended`).
"""

from __future__ import annotations

import os
import re
import time

import cv2


class SourceError(RuntimeError):
    """A source that cannot be opened or read; the text names it."""


def _is_device(spec: str) -> bool:
    return bool(re.fullmatch(r"\d+", spec) or re.fullmatch(r"/dev/video\d+", spec))


class Source:
    def __init__(self, spec: str, realtime: bool = True, capture=None):
        self.spec = spec
        self.kind = "device" if _is_device(spec) else ("file" if os.path.exists(spec) else "stream")
        if self.kind == "stream" and "://" not in spec:
            raise SourceError(f"source {spec!r}: no such file, and not a camera (/dev/videoN or an index) or a URL")
        self.realtime = realtime
        self.ended = False
        self._factory = capture or cv2.VideoCapture
        self.cap = None
        self.fps = 0.0
        self.frames = 0
        self.t0 = None
        self.open()

    def open(self) -> None:
        if self.kind == "device":
            index = int(re.sub(r"\D", "", self.spec))
            cap = self._factory(index, cv2.CAP_V4L2)
        else:
            cap = self._factory(self.spec)
        if cap is None or not cap.isOpened():
            raise SourceError(f"source {self.spec!r}: cannot open it ({self.kind})")
        self.cap = cap
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        self.fps = float(fps) if fps and fps == fps and fps > 0 else 25.0

    def reopen(self) -> bool:
        """Try to open a live source again; True when it is back."""
        try:
            if self.cap is not None:
                self.cap.release()
            self.open()
            return True
        except SourceError:
            return False

    @property
    def live(self) -> bool:
        return self.kind != "file"

    def read(self):
        """(frame or None, capture time as Unix seconds)."""
        ok, frame = self.cap.read()
        now = time.time()
        if not ok or frame is None:
            if self.kind == "file":
                self.ended = True
            return None, now
        if self.kind == "file":
            if self.t0 is None:
                self.t0 = now
            t = self.t0 + self.frames / self.fps
            if self.realtime and t > now:
                time.sleep(t - now)
            now = t
        self.frames += 1
        return frame, now

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
