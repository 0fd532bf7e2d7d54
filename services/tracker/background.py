"""The empty tank's image, for marker-less mode (pure: numpy and OpenCV, no I/O).

Given (`--background FILE.png`: a frame of the empty tank, e.g. the one `koi tracker calibrate
--image` used) or learned from the video: the per-pixel median of `samples` frames taken
`every_s` apart (default 15 frames over 4.2 s at the start). A fish that swims during the
learning is not in the median as long as it covers no pixel for half the samples; one that sits
still is, and the fish is then found only where it has left. Until the model is ready the
detector reports nothing.

After that the model follows slow changes of the light: each frame moves one band of rows (a
50th of the image, so the whole image every 50 frames) one grey level toward the frame, an
approximate running median, except inside the box around the fish.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


class Background:
    def __init__(self, image: np.ndarray | None = None, samples: int = 15, every_s: float = 0.3, bands: int = 50):
        self.image = None if image is None else np.ascontiguousarray(image, dtype=np.uint8)
        self.samples, self.every_s, self.bands = samples, every_s, bands
        self._taken: list[np.ndarray] = []
        self._t_last: float | None = None
        self._band = 0

    @property
    def ready(self) -> bool:
        return self.image is not None

    def learn(self, frame: np.ndarray, t: float) -> bool:
        """Take `frame` (captured at t, s) as a sample when one is due; True once the model is ready."""
        if self.image is not None:
            return True
        if self._t_last is None or t - self._t_last >= self.every_s - 1e-9:
            self._taken.append(frame.copy())
            self._t_last = t
        if len(self._taken) >= self.samples:
            self.image = np.median(np.stack(self._taken), axis=0).astype(np.uint8)
            self._taken = []
        return self.image is not None

    @classmethod
    def from_frames(cls, frames, **kw) -> "Background":
        """A model learned at once from frames spread over a video (the offline tool's way)."""
        bg = cls(**kw)
        stack = np.stack(list(frames))
        bg.image = np.median(stack, axis=0).astype(np.uint8)
        return bg

    def follow(self, frame: np.ndarray, exclude: tuple[int, int, int, int] | None = None) -> None:
        """One band of rows one grey level toward `frame`, the box `exclude` (u0, v0, u1, v1, px) left alone."""
        if self.image is None:
            return
        h = frame.shape[0]
        n = max(1, math.ceil(h / self.bands))
        r0 = (self._band % max(1, math.ceil(h / n))) * n
        r1 = min(h, r0 + n)
        self._band += 1
        bg, fr = self.image[r0:r1], frame[r0:r1]
        up = cv2.compare(fr, bg, cv2.CMP_GT) // 255
        down = cv2.compare(fr, bg, cv2.CMP_LT) // 255
        new = cv2.subtract(cv2.add(bg, up), down)
        if exclude is not None:
            u0, v0, u1, v1 = exclude
            a, b = max(r0, v0), min(r1, v1)
            if a < b:
                new[a - r0:b - r0, u0:u1] = bg[a - r0:b - r0, u0:u1]
        self.image[r0:r1] = new
