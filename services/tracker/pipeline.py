"""One frame in, one filtered pose out: the detector and the track together (pure), shared by the
live service (`koi tracker`) and the offline tool (`koi tracker track`)."""

from __future__ import annotations

from collections import Counter

from koi.services.tracker.background import Background
from koi.services.tracker.calibration import Calibration
from koi.services.tracker.detect import Detector
from koi.services.tracker.markerless import MarkerlessDetector
from koi.services.tracker.track import Track, TrackedPose

MODES = ("marker", "markerless")


class FrameTracker:
    """Counters: frames, detections, bridged (frames published from the filter alone), lost
    (tracks lost after the bridge), acquired (tracks started, the first included), and in
    marker-less mode background.learning (frames spent learning the empty tank).

    `mode`: "marker" (the red head and yellow tail markers, `detect`) or "markerless" (the
    silhouette against a background model, `markerless`; `background` the empty tank's image,
    else learned from the first frames)."""

    def __init__(self, cal: Calibration, bridge_s: float = 0.5, mode: str = "marker", background=None):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode = mode
        if mode == "marker":
            self.detector = Detector(cal)
        else:
            bg = background if isinstance(background, Background) else Background(background)
            self.detector = MarkerlessDetector(cal, bg)
        self.track = Track(bridge_s=bridge_s)
        self.counters: Counter[str] = Counter()
        self.events: list[str] = []  # "acquired" / "lost", drained by the caller for its log

    def step(self, frame, t: float) -> TrackedPose | None:
        """The pose at capture time t (s) of a BGR frame, or None (no fish, track lost)."""
        tr = self.track
        was_active = tr.active
        if self.mode == "marker":
            d = self.detector.detect(frame, tr.predicted_xy(t), tr.heading())
        else:
            learning = not self.detector.background.ready
            d = self.detector.detect(frame, tr.predicted_xy(t), tr.heading(), tr.velocity(), t)
            if learning:
                self.counters["background.learning"] += 1
        pose = tr.update(t, d)
        c = self.counters
        c["frames"] += 1
        if d is not None:
            c["detections"] += 1
        if pose is not None and not pose.measured:
            c["bridged"] += 1
        if not was_active and tr.active:
            self.events.append("acquired")
        if was_active and not tr.active:
            self.events.append("lost")
        c["acquired"], c["lost"] = tr.acquired, tr.lost
        return pose
