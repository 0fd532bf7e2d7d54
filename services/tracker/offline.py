"""`koi tracker track VIDEO --calibration cal.json --out poses.jsonl [--fps N]`: a recorded video
to poses, offline, with the live service's detector and filter (`FrameTracker`) and nothing but
the calibration file (`--detector markerless`: and the empty tank, `--background`, else the median of
15 frames spread over the video).

One JSON line per decoded frame: `frame` (0-based), `t` (frame / fps, s; fps from `--fps` or the
container), `x`, `y` (m), `yaw` (rad, filtered), `quality` in [0, 1] (below 1 when bridged); all
four null for a frame with no fish and no bridge. A progress line on stderr; the frames per second
at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2

from koi.services.helpfmt import HelpFormatter
from koi.services.tracker.pipeline import FrameTracker


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker track",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("video", metavar="VIDEO")
    ap.add_argument("--calibration", required=True, metavar="FILE")
    ap.add_argument("--out", required=True, metavar="FILE.jsonl")
    ap.add_argument("--fps", type=float, default=None, help="frames per second (default: the container's)")
    ap.add_argument("--bridge-s", type=float, default=0.5, metavar="S", help="longest bridge of missed frames, s")
    ap.add_argument("--no-progress", action="store_true")
    from koi.services.tracker.service import add_detector_flags

    add_detector_flags(ap)
    return ap


def learn_background(path: str, total: int, samples: int = 15):
    """Marker-less mode without --background: the median of `samples` frames spread evenly over
    the whole video (a first pass), so a fish that swims about is not in it; None when the video's
    length is unknown (the tracker then learns from the first frames as the live service does)."""
    import numpy as np

    from koi.services.tracker.background import Background

    if total < samples:
        return None
    cap = cv2.VideoCapture(path)
    want = set(np.linspace(0, total - 1, samples).round().astype(int).tolist())
    frames, i = [], 0
    while len(frames) < len(want):
        ok, f = cap.read()
        if not ok:
            break
        if i in want:
            frames.append(f)
        i += 1
    cap.release()
    return Background.from_frames(frames) if len(frames) >= samples // 2 else None


def main(argv=None) -> int:
    from koi.services.tracker.service import load_background, load_calibration

    ap = parser()
    a = ap.parse_args(argv)
    if a.fps is not None and not a.fps > 0:
        ap.error("--fps must be positive")
    cal = load_calibration(a.calibration, "tracker track")
    background = load_background(a.background, cal, "tracker track")
    cap = cv2.VideoCapture(a.video)
    if not cap.isOpened():
        print(f"koi tracker track: error: cannot open the video {a.video!r}", file=sys.stderr)
        return 2
    fps = a.fps or cap.get(cv2.CAP_PROP_FPS) or 0.0
    if not fps > 0:
        print(f"koi tracker track: error: {a.video!r} gives no frame rate: pass --fps", file=sys.stderr)
        return 2
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if a.detector == "markerless" and background is None:
        background = learn_background(a.video, total)
    tracker = FrameTracker(cal, a.bridge_s, a.detector, background)
    t0 = time.perf_counter()
    n = 0
    try:
        out = open(a.out, "w")
    except OSError as exc:
        print(f"koi tracker track: error: cannot write {a.out}: {exc.strerror}", file=sys.stderr)
        return 2
    with out:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if frame.shape[1] != cal.image_size[0] or frame.shape[0] != cal.image_size[1]:
                print(f"koi tracker track: error: frame {n} is {frame.shape[1]}x{frame.shape[0]}, the calibration is for "
                      f"{cal.image_size[0]}x{cal.image_size[1]}", file=sys.stderr)
                return 2
            t = n / fps
            p = tracker.step(frame, t)
            row = {"frame": n, "t": round(t, 6)}
            if p is None:
                row.update(x=None, y=None, yaw=None, quality=None)
            else:
                row.update(x=round(p.x, 6), y=round(p.y, 6), yaw=round(p.yaw, 6), quality=round(p.quality, 4))
            out.write(json.dumps(row) + "\n")
            n += 1
            if not a.no_progress and n % 25 == 0:
                print(f"\rframe {n}/{total or '?'}", end="", file=sys.stderr, flush=True)
    cap.release()
    wall = time.perf_counter() - t0
    c = tracker.counters
    if not a.no_progress:
        print("", file=sys.stderr)
    print(f"{n} frames in {wall:.1f} s ({n / max(wall, 1e-9):.0f} frames/s): {c['detections']} detected, "
          f"{c['bridged']} bridged, track acquired {c['acquired']} and lost {c['lost']} times; poses in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
