"""The tracker's figures: frames per second on one core, accuracy against ground truth, detection rate.

For each size (1280x720, 1920x1080) it renders a video with `koi tracker render` (a physics
fish with walls, turns along the walls, glare) using a look and seed not used while developing
(listed below and printed), then runs the offline pipeline over it (the live service's
FrameTracker): decode time and detect + filter time per frame (medians), frames per second of
the two together, position error (median, p95, mm) and heading error (median, p95, deg) of the
published poses against the truth, the share of frames with a detection, and the processing
latency from a decoded frame to its pose (median, p95, ms).

    taskset -c 0 python bench/tracker_bench.py [--seconds 20]

(one core: OpenCV's own threads are set to 1 here; taskset pins the process.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from koi.services.tracker.calibration import Calibration  # noqa: E402
from koi.services.tracker.pipeline import FrameTracker  # noqa: E402
from koi.services.tracker.synth import main as render_main  # noqa: E402

# magnitudes and seed not used while developing (the tests use seeds 2-11 and Look's defaults or
# lighting 0.35 / ripples 24 / glare 150 x 3 / noise 6 / blur 1.0)
LOOK = ["--lighting", "0.3", "--ripples", "22", "--glare", "140", "--glare-spots", "3", "--noise", "5",
        "--blur", "0.9", "--tilt", "0.03", "--seed", "101"]


def run(size: str, seconds: float, tmp: Path) -> dict:
    out = tmp / size
    render_main(["--out", str(out), "--seconds", str(seconds), "--size", size, *LOOK])
    cal = Calibration.load(out / "calibration.json")
    truth = [json.loads(line) for line in open(out / "truth.jsonl")]
    cap = cv2.VideoCapture(str(out / "video.avi"))
    tracker = FrameTracker(cal)
    dec, proc, poses = [], [], []
    n = 0
    while True:
        t0 = time.perf_counter()
        ok, frame = cap.read()
        t1 = time.perf_counter()
        if not ok:
            break
        p = tracker.step(frame, n / 25.0)
        t2 = time.perf_counter()
        dec.append(t1 - t0)
        proc.append(t2 - t1)
        poses.append(p)
        n += 1
    pos, yaw = [], []
    for p, t in zip(poses, truth):
        if p is not None:
            pos.append(math.hypot(p.x - t["x"], p.y - t["y"]))
            yaw.append(abs(math.remainder(p.yaw - t["yaw"], 2 * math.pi)))
    pos, yaw = np.array(pos) * 1000, np.degrees(yaw)
    per = np.median(np.array(dec) + np.array(proc))
    return {"size": size, "frames": n, "decode_ms": 1000 * np.median(dec), "track_ms": 1000 * np.median(proc),
            "fps": 1.0 / per, "fps_track_only": 1.0 / np.median(proc), "pos_mm": (np.median(pos), np.percentile(pos, 95)),
            "yaw_deg": (np.median(yaw), np.percentile(yaw, 95)),
            "detected": tracker.counters["detections"] / max(1, n), "latency_ms": (1000 * np.median(proc),
                                                                                    1000 * np.percentile(proc, 95))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--sizes", nargs="+", default=["1280x720", "1920x1080"])
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, pinned to {cores}; "
          f"OpenCV {cv2.__version__} with 1 thread; look: {' '.join(LOOK)}")
    with tempfile.TemporaryDirectory() as tmp:
        for size in a.sizes:
            r = run(size, a.seconds, Path(tmp))
            print(f"{r['size']}: {r['frames']} frames; decode {r['decode_ms']:.2f} ms + detect and filter "
                  f"{r['track_ms']:.2f} ms per frame (medians) = {r['fps']:.0f} frames/s ({r['fps_track_only']:.0f} without "
                  f"the decode); position error median {r['pos_mm'][0]:.2f} mm, p95 {r['pos_mm'][1]:.2f} mm; heading "
                  f"error median {r['yaw_deg'][0]:.2f} deg, p95 {r['yaw_deg'][1]:.2f} deg; detected in "
                  f"{100 * r['detected']:.1f} % of frames; frame-to-pose latency median {r['latency_ms'][0]:.2f} ms, "
                  f"p95 {r['latency_ms'][1]:.2f} ms", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
