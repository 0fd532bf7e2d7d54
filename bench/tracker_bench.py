"""The tracker's figures: frames per second on one core, accuracy against ground truth, detection
rate, and the latency from a frame's capture to its pose arriving over the bus.

`--part fps`: for each size (1280x720, 1920x1080) and detector (marker: a robot with the red and
yellow markers; markerless: one without, the background learned from the video as `koi tracker
track` does) it renders a video with `koi tracker render` (a physics fish with walls, turns along
the walls, glare; XVID, the renderer's default) using a look and seed not used while developing
(listed below and printed), then runs the offline pipeline over it (the live service's
FrameTracker): decode time and detect + filter time per frame (medians), frames per second of
the two together, position error (median, p95, mm) and heading error (median, p95, deg) of the
published poses against the truth, the share of frames with a detection, and the processing
latency from a decoded frame to its pose (median, p95, ms). The MJPG decode (what a USB camera
sends) is printed beside it.

`--part render`: the synthetic camera (`koi tracker --source synthetic:WxH`, the lab in a box's
camera) drawing a bent, swimming fish with the default look at each size: ms per frame (median
and p95 over 100 frames), the share of a 25 Hz frame period it takes.

`--part latency`: a router and `koi tracker --source VIDEO` (the live service, the video played at
its 25 fps) as processes on loopback and a subscriber here: for every pose, its arrival time here
minus its `stamp` (the frame's capture time) - capture -> decode -> detect -> filter -> publish ->
router -> subscriber, for each detector at 1280x720 (median, p95, p99, max, ms).

    taskset -c 0 python bench/tracker_bench.py --part fps [--seconds 20]
    taskset -c 0 python bench/tracker_bench.py --part render
    python bench/tracker_bench.py --part latency

(one core for the frame rate: OpenCV's own threads are set to 1 here and taskset pins the
process; the latency part runs unpinned, as the lab runs.)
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
from koi.services.tracker.offline import learn_background  # noqa: E402
from koi.services.tracker.pipeline import FrameTracker  # noqa: E402
from koi.services.tracker.synth import main as render_main  # noqa: E402

# magnitudes and seed not used while developing (the tests use seeds 2-11 and Look's defaults or
# lighting 0.35 / ripples 24 / glare 150 x 3 / noise 6 / blur 1.0)
LOOK = ["--lighting", "0.3", "--ripples", "22", "--glare", "140", "--glare-spots", "3", "--noise", "5",
        "--blur", "0.9", "--tilt", "0.03", "--seed", "101"]


def render(size: str, seconds: float, tmp: Path, detector: str, codec: str = "xvid") -> Path:
    out = tmp / f"{size}-{detector}-{codec}"
    render_main(["--out", str(out), "--seconds", str(seconds), "--size", size, "--codec", codec, *LOOK,
                 *(["--no-markers"] if detector == "markerless" else [])])
    return out


def decode_ms(video: Path) -> float:
    cap = cv2.VideoCapture(str(video))
    times = []
    while True:
        t0 = time.perf_counter()
        ok, _ = cap.read()
        if not ok:
            break
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def run(size: str, seconds: float, tmp: Path, detector: str) -> dict:
    out = render(size, seconds, tmp, detector)
    cal = Calibration.load(out / "calibration.json")
    truth = [json.loads(line) for line in open(out / "truth.jsonl")]
    background = None
    if detector == "markerless":
        background = learn_background(str(out / "video.avi"), len(truth))
    cap = cv2.VideoCapture(str(out / "video.avi"))
    tracker = FrameTracker(cal, mode=detector, background=background)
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
    mjpg = render(size, 2.0, tmp, detector, "mjpg") / "video.avi"
    return {"size": size, "detector": detector, "frames": n, "decode_ms": 1000 * np.median(dec),
            "mjpg_decode_ms": decode_ms(mjpg), "track_ms": 1000 * np.median(proc),
            "fps": 1.0 / per, "fps_track_only": 1.0 / np.median(proc), "pos_mm": (np.median(pos), np.percentile(pos, 95)),
            "yaw_deg": (np.median(yaw), np.percentile(yaw, 95)),
            "detected": tracker.counters["detections"] / max(1, n), "latency_ms": (1000 * np.median(proc),
                                                                                    1000 * np.percentile(proc, 95))}


def bus_latency(video: Path, detector: str, logs: Path) -> dict:
    """Capture-to-arrival latency of the live service's poses over a router on loopback."""
    import argparse as _ap

    import zenoh

    from koi.proto import Keys, decode
    from koi.services.runtime.flags import zenoh_config
    from koi.services.up import procs

    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start("router", "koi.services.router", ["--listen", endpoint], logs)
    children = [router]
    try:
        procs.wait_port(router, port, 10)
        s = zenoh.open(zenoh_config(_ap.Namespace(config=None, mode="client", connect=[endpoint], listen=None, cfg=[])))
        got = []
        sub = s.declare_subscriber(Keys().fish("fish1", "pose"),
                                   lambda smp: got.append((time.time(), smp.payload.to_bytes())))
        child = procs.start(f"tracker-{detector}", "koi.services.tracker",
                            ["--connect", endpoint, "--source", str(video / "video.avi"), "--calibration",
                             str(video / "calibration.json"), "--detector", detector], logs)
        children.append(child)
        deadline = time.monotonic() + 120
        while child.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.2)
        sub.undeclare()
        s.close()
        lat = np.array([t - decode("pose", b).stamp for t, b in got]) * 1000
        lat = lat[25:]  # the first second: the processes still warming up
        return {"detector": detector, "poses": len(got), "ms": (np.median(lat), np.percentile(lat, 95),
                                                              np.percentile(lat, 99), lat.max())}
    finally:
        for c in children:
            c.proc.terminate()
        for c in children:
            c.proc.wait(5)


def render_ms(size: str, frames: int = 100) -> tuple[float, float]:
    """The synthetic camera's time per frame at `size` (median, p95, ms)."""
    from koi.services.tracker.render import Renderer, default_calibration

    w, h = (int(v) for v in size.split("x"))
    ren = Renderer(default_calibration((w, h)), seed=11)
    times = []
    for i in range(frames):
        t = 0.04 * i
        joints = [0.3 * np.sin(2 * np.pi * t + 0.6 * j) for j in range(3)]
        t0 = time.perf_counter()
        ren.render(0.6 + 0.01 * i, 1.0 + 0.2 * np.sin(t), 0.3 * np.sin(t), joints, t=t)
        times.append(time.perf_counter() - t0)
    ms = np.asarray(times) * 1000
    return float(np.median(ms)), float(np.percentile(ms, 95))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=["fps", "render", "latency", "all"], default="all")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--sizes", nargs="+", default=["1280x720", "1920x1080"])
    ap.add_argument("--detectors", nargs="+", default=["marker", "markerless"])
    a = ap.parse_args()
    cv2.setNumThreads(1)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, pinned to {cores}; "
          f"OpenCV {cv2.__version__} with 1 thread; look: {' '.join(LOOK)}")
    with tempfile.TemporaryDirectory() as tmp:
        if a.part in ("fps", "all"):
            for size in a.sizes:
                for det in a.detectors:
                    r = run(size, a.seconds, Path(tmp), det)
                    print(f"{r['size']} {r['detector']}: {r['frames']} frames; decode {r['decode_ms']:.2f} ms (XVID; MJPG "
                          f"{r['mjpg_decode_ms']:.2f} ms) + detect and filter {r['track_ms']:.2f} ms per frame (medians) = "
                          f"{r['fps']:.0f} frames/s ({r['fps_track_only']:.0f} without the decode); position error median "
                          f"{r['pos_mm'][0]:.2f} mm, p95 {r['pos_mm'][1]:.2f} mm; heading error median {r['yaw_deg'][0]:.2f} "
                          f"deg, p95 {r['yaw_deg'][1]:.2f} deg; detected in {100 * r['detected']:.1f} % of frames; "
                          f"frame-to-pose processing median {r['latency_ms'][0]:.2f} ms, p95 {r['latency_ms'][1]:.2f} ms",
                          flush=True)
        if a.part in ("render", "all"):
            for size in a.sizes:
                med, p95 = render_ms(size)
                print(f"synthetic camera {size}: {med:.2f} ms per frame (median; p95 {p95:.2f}), "
                      f"{100 * med / 40:.0f} % of a 25 Hz frame period", flush=True)
        if a.part in ("latency", "all"):
            for det in a.detectors:
                video = render("1280x720", 12.0, Path(tmp), det)
                r = bus_latency(video, det, Path(tmp))
                print(f"bus latency 1280x720 {det} (capture -> pose arriving at a subscriber through the router, "
                      f"{r['poses']} poses): median {r['ms'][0]:.2f} ms, p95 {r['ms'][1]:.2f} ms, p99 {r['ms'][2]:.2f} ms, "
                      f"max {r['ms'][3]:.2f} ms", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
