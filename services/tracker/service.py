"""`koi tracker --source S --calibration FILE`: the overhead camera to the fish's pose.

Reads frames from `--source` (a V4L2 camera `/dev/videoN` or an index, a video file, an
RTSP/HTTP stream: `koi.services.tracker.sources`; or `synthetic:[WxH]`: the sim's truth,
`koi sim --truth`, rendered by the synthetic camera), finds the fish in each (`--detector marker`, the
default: `koi.services.tracker.detect`; `--detector markerless`: `koi.services.tracker.markerless`,
the silhouette against the empty tank, `--background` or learned from the first 4.2 s), filters the track (`koi.services.tracker.track`) and publishes
`<prefix>/<fish>/pose` (source `tracker`, `stamp` = the frame's capture time, `quality`) at the
camera's rate. A live source that drops out is reopened with a backoff (0.5 s doubling to 8 s);
the service keeps running and says so in its info (`source`: up / retrying) and log. A video
file plays at its own rate and the service exits at its end (`--loop`: from the start again).

Subcommands: `koi tracker calibrate` writes a calibration file, `koi tracker track` tracks a
video offline to JSON lines, `koi tracker render` draws a synthetic video with ground truth.
Info state: source, state, fps; counters: frames, detections, bridged, acquired, lost (and
background.learning in marker-less mode).
"""

from __future__ import annotations

import argparse
import sys
import threading

from koi.proto import Pose
from koi.services.helpfmt import HelpFormatter
from koi.services.runtime import Node, add_zenoh_flags
from koi.services.tracker.calibration import Calibration, CalibrationError
from koi.services.tracker.pipeline import MODES, FrameTracker
from koi.services.tracker.sources import Source, SourceError

BACKOFF = (0.5, 8.0)  # s: first retry, longest wait


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker", description=__doc__.split("\n\n")[0],
                                 epilog="subcommands: koi tracker calibrate | track | render (each has --help)")
    ap.add_argument("--source", required=True, metavar="S",
                    help="/dev/videoN or an index (V4L2), a video file, an rtsp:// or http:// stream, or synthetic:[WxH] "
                         "(render the sim's truth: koi sim --truth)")
    ap.add_argument("--calibration", metavar="FILE",
                    help="calibration file (koi tracker calibrate); with synthetic: the synthetic camera's if omitted")
    ap.add_argument("--seed", type=int, default=0, help="synthetic: the look's random choices (lighting, glare, noise)")
    ap.add_argument("--bridge-s", type=float, default=0.5, metavar="S",
                    help="publish the filter's prediction for at most this long without a detection, s")
    ap.add_argument("--loop", action="store_true", help="a video file: play it again from the start at its end")
    add_detector_flags(ap)
    add_zenoh_flags(ap)
    return ap


def add_detector_flags(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--detector", choices=MODES, default="marker",
                    help="marker: the red head and yellow tail markers; markerless: the fish's silhouette against the "
                         "empty tank (a background model)")
    ap.add_argument("--background", metavar="FILE.png",
                    help="markerless: an image of the empty tank (default: learned from the first frames; synthetic: "
                         "the renderer's empty tank)")


def load_background(path: str | None, cal: Calibration, tool: str):
    """The --background image (BGR, the calibration's size) or None; exits 2 with the reason."""
    if path is None:
        return None
    import cv2

    from pathlib import Path

    img = cv2.imread(path) if Path(path).is_file() else None
    if img is None:
        print(f"koi {tool}: error: cannot read the background image {path!r}", file=sys.stderr)
        raise SystemExit(2)
    if (img.shape[1], img.shape[0]) != tuple(cal.image_size):
        print(f"koi {tool}: error: the background {path!r} is {img.shape[1]}x{img.shape[0]}, the calibration is for "
              f"{cal.image_size[0]}x{cal.image_size[1]}", file=sys.stderr)
        raise SystemExit(2)
    return img


def load_calibration(path: str, tool: str) -> Calibration:
    try:
        return Calibration.load(path)
    except CalibrationError as exc:
        print(f"koi {tool}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


class PoseOut:
    """What both services do with a frame's result, on the node's loop: log the track's
    acquisitions and losses, copy its counters into the node's, publish the pose (source
    `tracker`, stamped with the frame's capture time), and keep the frame rate."""

    def __init__(self, node: Node, tracker: FrameTracker):
        self.node, self.tracker = node, tracker
        self.seq = 0
        self.fps = 0.0
        self._times: list[float] = []

    def frame_seen(self, t: float) -> None:
        self._times = (self._times + [t])[-50:]
        if len(self._times) > 1:
            self.fps = (len(self._times) - 1) / max(1e-9, self._times[-1] - self._times[0])

    def emit(self, pose, t: float, events) -> None:
        for e in events:
            (self.node.log.info if e == "acquired" else self.node.log.warning)("track %s", e)
        for k, v in self.tracker.counters.items():
            self.node.counters[k] = v
        if pose is not None:
            self.node.publish("pose", Pose(self.node.fish, self.seq, t, pose.x, pose.y, pose.yaw, "tracker",
                                           quality=round(pose.quality, 4)))
            self.seq += 1


class SyntheticService:
    """`--source synthetic:[WxH]`: each truth frame of the sim (`<prefix>/<fish>/truth`, with the
    joint angles) is rendered by the synthetic camera and tracked like a camera's frame. The
    newest frame is the one taken: a frame still waiting when a newer one has come is skipped
    (`synthetic.skipped`), as a camera's driver that the tracker cannot keep up with hands over
    its latest frame and drops the rest. A late sim (truth frames arriving after their stamp)
    costs no frames by itself."""

    def __init__(self, node: Node, cal: Calibration, bridge_s: float, seed: int, mode: str = "marker",
                 background=None):
        from koi.services.tracker.render import Renderer

        self.node = node
        # marker-less mode sees a robot without markers, against the renderer's empty tank
        self.renderer = Renderer(cal, seed=seed, markers=mode == "marker")
        if mode == "markerless" and background is None:
            background = self.renderer.render(0.0, 0.0, 0.0, fish=False)
        self.tracker = FrameTracker(cal, bridge_s, mode, background)
        self.out = PoseOut(node, self.tracker)
        self.waiting = None  # the newest truth frame not yet rendered
        node.subscribe("truth", self.on_truth)

    def state(self) -> dict:
        return {"source": "synthetic", "kind": "synthetic", "state": "up", "fps": round(self.out.fps, 2)}

    def on_truth(self, msg, _key) -> None:
        if self.waiting is not None:
            self.node.counters["synthetic.skipped"] += 1
        else:  # the frame is taken after the messages already queued on the loop: a newer one replaces it
            self.node.call_soon(self._take)
        self.waiting = msg

    def _take(self) -> None:
        msg, self.waiting = self.waiting, None
        if msg is None:
            return
        frame = self.renderer.render(msg.x, msg.y, msg.yaw, msg.joints, t=msg.t or 0.0)
        pose = self.tracker.step(frame, msg.stamp)
        self.out.frame_seen(msg.stamp)
        self.out.emit(pose, msg.stamp, list(self.tracker.events))
        self.tracker.events.clear()


def synthetic_size(spec: str) -> tuple[int, int] | None:
    """(w, h) of `synthetic:[WxH]` (default 1280x720), None for any other source."""
    if not spec.startswith("synthetic:"):
        return None
    rest = spec[len("synthetic:"):]
    if not rest:
        return (1280, 720)
    try:
        w, h = (int(v) for v in rest.lower().split("x"))
    except ValueError:
        raise SourceError(f"source {spec!r}: synthetic:WxH, e.g. synthetic:1280x720") from None
    if w < 64 or h < 64:
        raise SourceError(f"source {spec!r}: the synthetic camera needs at least 64x64")
    return (w, h)


class TrackerService:
    def __init__(self, node: Node, source: Source, cal: Calibration, bridge_s: float, loop: bool, mode: str = "marker",
                 background=None):
        self.node, self.source, self.loop = node, source, loop
        self.tracker = FrameTracker(cal, bridge_s, mode, background)
        self.out = PoseOut(node, self.tracker)
        self.state_name = "up"
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._capture, name="capture", daemon=True)
        node.at_close(self._close)

    def start(self) -> None:
        self.thread.start()

    def state(self) -> dict:
        return {"source": self.source.spec, "kind": self.source.kind, "state": self.state_name,
                "fps": round(self.out.fps, 2)}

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
            events = list(self.tracker.events)
            self.tracker.events.clear()
            self.node.call_soon(self._emit, pose, t, events)

    def _count(self, name: str) -> None:
        self.node.counters[name] += 1

    def _emit(self, pose, t: float, events) -> None:
        self.out.frame_seen(t)
        self.out.emit(pose, t, events)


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
    try:
        size = synthetic_size(args.source)
    except SourceError as exc:
        print(f"koi tracker: error: {exc}", file=sys.stderr)
        return 2
    if args.calibration is None and size is None:
        ap.error("--calibration is required (koi tracker calibrate writes one)")
    if args.calibration is not None:
        cal = load_calibration(args.calibration, "tracker")
    else:
        from koi.services.tracker.render import default_calibration

        cal = default_calibration(size)
    background = load_background(args.background, cal, "tracker")
    config = {"source": args.source, "calibration": args.calibration or "synthetic", "bridge_s": args.bridge_s,
              "fish": args.fish, "prefix": args.prefix, "image_size": list(cal.image_size), "detector": args.detector,
              "background": args.background or ("learned" if args.detector == "markerless" and size is None else None)}
    if size is not None:
        node = Node("tracker", args, config)
        svc = SyntheticService(node, cal, args.bridge_s, args.seed, args.detector, background)
        node.state = svc.state
        return node.run()
    try:
        source = Source(args.source)
    except SourceError as exc:
        print(f"koi tracker: error: {exc}", file=sys.stderr)
        return 2
    node = Node("tracker", args, config)
    svc = TrackerService(node, source, cal, args.bridge_s, args.loop, args.detector, background)
    node.state = svc.state
    node.call_soon(svc.start)
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
