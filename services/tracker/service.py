"""`koi tracker --source S --calibration FILE`: the overhead camera to the fish's pose.

Reads frames from `--source` (a V4L2 camera `/dev/videoN` or an index, a video file, an
RTSP/HTTP stream: `koi.services.tracker.sources`), finds the fish in each (marker mode:
`koi.services.tracker.detect`), filters the track (`koi.services.tracker.track`) and publishes
`<prefix>/<fish>/pose` (source `tracker`, `stamp` = the frame's capture time, `quality`) at the
camera's rate. A live source that drops out is reopened with a backoff (0.5 s doubling to 8 s);
the service keeps running and says so in its info (`source`: up / retrying) and log. A video
file plays at its own rate and the service exits at its end (`--loop`: from the start again).

Subcommands: `koi tracker calibrate` writes a calibration file, `koi tracker track` tracks a
video offline to JSON lines, `koi tracker render` draws a synthetic video with ground truth.
Info state: source, state, fps; counters: frames, detections, bridged, acquired, lost.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from koi.proto import Pose
from koi.services.helpfmt import HelpFormatter
from koi.services.runtime import Node, add_zenoh_flags
from koi.services.tracker.calibration import Calibration, CalibrationError
from koi.services.tracker.pipeline import FrameTracker
from koi.services.tracker.sources import Source, SourceError

BACKOFF = (0.5, 8.0)  # s: first retry, longest wait


def add_calibration_flag(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--calibration", required=True, metavar="FILE", help="calibration file (koi tracker calibrate)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker", description=__doc__.split("\n\n")[0],
                                 epilog="subcommands: koi tracker calibrate | track | render (each has --help)")
    ap.add_argument("--source", required=True, metavar="S",
                    help="/dev/videoN or an index (V4L2), a video file, or an rtsp:// or http:// stream")
    add_calibration_flag(ap)
    ap.add_argument("--bridge-s", type=float, default=0.5, metavar="S",
                    help="publish the filter's prediction for at most this long without a detection, s")
    ap.add_argument("--loop", action="store_true", help="a video file: play it again from the start at its end")
    add_zenoh_flags(ap)
    return ap


def load_calibration(path: str, tool: str) -> Calibration:
    try:
        return Calibration.load(path)
    except CalibrationError as exc:
        print(f"koi {tool}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


class TrackerService:
    def __init__(self, node: Node, source: Source, cal: Calibration, bridge_s: float, loop: bool):
        self.node, self.source, self.loop = node, source, loop
        self.tracker = FrameTracker(cal, bridge_s)
        self.seq = 0
        self.state_name = "up"
        self.fps = 0.0
        self._times: list[float] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._capture, name="capture", daemon=True)
        node.at_close(self._close)

    def start(self) -> None:
        self.thread.start()

    def state(self) -> dict:
        return {"source": self.source.spec, "kind": self.source.kind, "state": self.state_name, "fps": round(self.fps, 2)}

    def _close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        self.source.close()

    # the capture thread: read, track, hand the pose to the node's loop
    def _capture(self) -> None:
        src, log = self.source, self.node.log
        wait = BACKOFF[0]
        while not self._stop.is_set():
            frame, t = src.read()
            if frame is None:
                if src.kind == "file":
                    if self.loop:
                        src.reopen()
                        src.t0, src.frames, src.ended = None, 0, False
                        continue
                    log.info("end of the video after %d frames", src.frames)
                    self.state_name = "ended"
                    self.node.call_soon(self.node.stop)
                    return
                if self.state_name != "retrying":
                    log.warning("source %s delivered no frame: retrying with a backoff", src.spec)
                    self.state_name = "retrying"
                    self.node.call_soon(self._count, "source.dropouts")
                if self._stop.wait(wait):
                    return
                wait = min(2 * wait, BACKOFF[1])
                if src.reopen():
                    log.info("source %s is back", src.spec)
                    self.state_name, wait = "up", BACKOFF[0]
                continue
            pose = self.tracker.step(frame, t)
            self._times.append(t)
            if len(self._times) > 50:
                self._times.pop(0)
                self.fps = (len(self._times) - 1) / max(1e-9, self._times[-1] - self._times[0])
            self.node.call_soon(self._publish, pose, t, list(self.tracker.events))
            self.tracker.events.clear()

    def _count(self, name: str) -> None:
        self.node.counters[name] += 1

    def _publish(self, pose, t: float, events) -> None:
        for e in events:
            (self.node.log.info if e == "acquired" else self.node.log.warning)("track %s", e)
        for k, v in self.tracker.counters.items():
            self.node.counters[k] = v
        if pose is None:
            return
        self.node.publish("pose", Pose(self.node.fish, self.seq, t, pose.x, pose.y, pose.yaw, "tracker",
                                       quality=round(pose.quality, 4)))
        self.seq += 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    sub = argv[:1]
    if sub == ["calibrate"]:
        from koi.services.tracker.calibrate import main as calibrate_main

        return calibrate_main(argv[1:])
    if sub == ["track"]:
        from koi.services.tracker.offline import main as track_main

        return track_main(argv[1:])
    if sub == ["render"]:
        from koi.services.tracker.synth import main as render_main

        return render_main(argv[1:])
    ap = parser()
    args = ap.parse_args(argv)
    if not args.bridge_s >= 0:
        ap.error("--bridge-s must be >= 0")
    cal = load_calibration(args.calibration, "tracker")
    try:
        source = Source(args.source)
    except SourceError as exc:
        print(f"koi tracker: error: {exc}", file=sys.stderr)
        return 2
    config = {"source": args.source, "calibration": args.calibration, "bridge_s": args.bridge_s, "fish": args.fish,
              "prefix": args.prefix, "image_size": list(cal.image_size)}
    node = Node("tracker", args, config)
    svc = TrackerService(node, source, cal, args.bridge_s, args.loop)
    node.state = svc.state
    node.call_soon(svc.start)
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
