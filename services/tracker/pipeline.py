"""One frame in, one filtered pose out: the detector and the track together (pure), shared by the
live service (`koi tracker`) and the offline tool (`koi tracker track`)."""

from __future__ import annotations

from collections import Counter

from koi.services.tracker.calibration import Calibration
from koi.services.tracker.detect import Detector
from koi.services.tracker.track import Track, TrackedPose


class FrameTracker:
    """Counters: frames, detections, bridged (frames published from the filter alone), lost
    (tracks lost after the bridge), acquired (tracks started, the first included)."""

    def __init__(self, cal: Calibration, bridge_s: float = 0.5):
        self.detector = Detector(cal)
        self.track = Track(bridge_s=bridge_s)
        self.counters: Counter[str] = Counter()
        self.events: list[str] = []  # "acquired" / "lost", drained by the caller for its log

    def step(self, frame, t: float) -> TrackedPose | None:
        """The pose at capture time t (s) of a BGR frame, or None (no fish, track lost)."""
        tr = self.track
        was_active = tr.active
        d = self.detector.detect(frame, tr.predicted_xy(t), tr.heading())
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
