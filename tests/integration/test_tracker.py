"""The tracker as real processes: the live service on a video file publishes the fish's pose at
the file's rate; the offline tool and the calibration tool on a rendered video; clear errors."""

import json
import math
import time

import numpy as np
import pytest

from koi.proto import decode
from koi.proto.keys import Keys

KEYS = Keys("koi")

# its module fixture is built once: under xdist (--dist loadgroup) the whole module runs on one worker
pytestmark = pytest.mark.xdist_group("tracker_video")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A rendered 3 s video (640 x 360, 25 fps) with its truth and calibration."""
    from koi.services.tracker.synth import main

    out = tmp_path_factory.mktemp("video")
    assert main(["--out", str(out), "--seconds", "3", "--size", "640x360", "--seed", "5"]) == 0
    return out


def truth_and_poses(out, poses_file):
    truth = [json.loads(line) for line in open(out / "truth.jsonl")]
    poses = [json.loads(line) for line in open(poses_file)]
    return truth, poses


def test_offline_track_matches_the_truth_frame_by_frame(video, tmp_path, koi):
    r = koi("tracker", "track", str(video / "video.avi"), "--calibration", str(video / "calibration.json"),
            "--out", str(tmp_path / "poses.jsonl"))
    assert r.returncode == 0, r.stderr
    assert "frames/s" in r.stdout
    truth, poses = truth_and_poses(video, tmp_path / "poses.jsonl")
    assert len(poses) == len(truth) == 75
    assert [p["frame"] for p in poses] == list(range(75)) and poses[1]["t"] == pytest.approx(0.04)
    err = [math.hypot(p["x"] - t["x"], p["y"] - t["y"]) for p, t in zip(poses, truth)]
    yaw = [abs(math.remainder(p["yaw"] - t["yaw"], 2 * math.pi)) for p, t in zip(poses, truth)]
    # 640 x 360 through MJPG: about 5 mm per pixel
    assert np.median(err) < 0.006 and np.percentile(err, 95) < 0.012, err
    assert np.degrees(np.median(yaw)) < 1.5, np.degrees(yaw)
    assert all(0 < p["quality"] <= 1 for p in poses)


def test_calibrate_finds_the_tank_outline(video, tmp_path, koi):
    r = koi("tracker", "calibrate", "--image", str(video / "frame0.png"), "--out", str(tmp_path / "cal.json"))
    assert r.returncode == 0, r.stderr
    assert "RMS distance" in r.stdout and "tank (0, 0)" in r.stdout
    found = np.array(json.loads((tmp_path / "cal.json").read_text())["corners_px"])
    true = np.array(json.loads((video / "calibration.json").read_text())["corners_px"])
    assert np.max(np.hypot(*(found - true).T)) < 1.5  # px
    r = koi("tracker", "calibrate", "--image", str(video / "frame0.png"), "--corners", "1,2 3,4",
            "--out", str(tmp_path / "x.json"))
    assert r.returncode == 2 and "four points" in r.stderr and "Traceback" not in r.stderr


def test_offline_markerless_track_of_a_robot_without_markers(tmp_path, koi):
    """`--detector markerless` on videos of a robot without markers, against the empty tank's
    image (--background) and against the background learned from a longer video itself (the
    median of 15 frames over the video: the fish must not cover a pixel for half of it); poses
    within a few mm of the truth; a missing background image is a clear error."""
    from koi.services.tracker.synth import main

    for name, size, seconds, bg in (("given", "960x540", "3", True), ("learned", "640x360", "12", False)):
        out = tmp_path / name
        assert main(["--out", str(out), "--seconds", seconds, "--size", size, "--seed", "6", "--no-markers"]) == 0
        r = koi("tracker", "track", str(out / "video.avi"), "--calibration", str(out / "calibration.json"),
                "--out", str(tmp_path / "poses.jsonl"), "--detector", "markerless", "--no-progress",
                *(["--background", str(out / "frame0.png")] if bg else []))
        assert r.returncode == 0, r.stderr
        truth, poses = truth_and_poses(out, tmp_path / "poses.jsonl")
        assert len(poses) == len(truth) and all(p["x"] is not None for p in poses)
        err = [math.hypot(p["x"] - t["x"], p["y"] - t["y"]) for p, t in zip(poses, truth)]
        yaw = [abs(math.remainder(p["yaw"] - t["yaw"], 2 * math.pi)) for p, t in zip(poses, truth)]
        assert np.median(err) < 0.005 and np.degrees(max(yaw)) < 5, (name, err, np.degrees(yaw))
    r = koi("tracker", "track", str(out / "video.avi"), "--calibration", str(out / "calibration.json"),
            "--out", str(tmp_path / "p2.jsonl"), "--detector", "markerless", "--background", str(tmp_path / "none.png"))
    assert r.returncode == 2 and "cannot read the background image" in r.stderr and "WARN" not in r.stderr


def test_calibrate_with_aruco_markers_and_with_a_distorting_lens(tmp_path, koi):
    from koi.services.tracker.synth import main

    out = tmp_path / "cam"
    assert main(["--out", str(out), "--seconds", "0.1", "--size", "1280x720", "--aruco", "--k1", "-0.15"]) == 0
    r = koi("tracker", "calibrate", "--image", str(out / "frame0.png"), "--out", str(tmp_path / "cal.json"))
    assert r.returncode == 0, r.stderr
    assert "lens distortion estimated" in r.stdout
    assert json.loads((tmp_path / "cal.json").read_text())["distortion"]["dist"][0] < -0.1
    straight = tmp_path / "straight"
    assert main(["--out", str(straight), "--seconds", "0.1", "--size", "1280x720", "--aruco"]) == 0
    r = koi("tracker", "calibrate", "--image", str(straight / "aruco.png"), "--aruco", str(straight / "aruco.json"),
            "--out", str(tmp_path / "ar.json"))
    assert r.returncode == 0, r.stderr
    assert "ArUco markers found: 8" in r.stdout and "predicted from the others" in r.stdout
    found = np.array(json.loads((tmp_path / "ar.json").read_text())["corners_px"])
    true = np.array(json.loads((straight / "calibration.json").read_text())["corners_px"])
    assert np.max(np.hypot(*(found - true).T)) < 2.0  # px
    r = koi("tracker", "calibrate", "--image", str(straight / "frame0.png"), "--aruco", str(straight / "aruco.json"),
            "--out", str(tmp_path / "x.json"))
    assert r.returncode == 2 and "found 0 of the layout's 8 ArUco markers" in r.stderr and "Traceback" not in r.stderr


def test_bad_calibration_and_missing_camera_fail_with_a_message(video, tmp_path, koi):
    (tmp_path / "bad.json").write_text('{"schema": 1}')
    r = koi("tracker", "--source", str(video / "video.avi"), "--calibration", str(tmp_path / "bad.json"))
    assert r.returncode == 2 and "missing image_size" in r.stderr and "Traceback" not in r.stderr
    r = koi("tracker", "--source", "/dev/video97", "--calibration", str(video / "calibration.json"))
    assert r.returncode == 2 and "/dev/video97" in r.stderr and "cannot open" in r.stderr
    r = koi("tracker", "--source", str(tmp_path / "none.avi"), "--calibration", str(video / "calibration.json"))
    assert r.returncode == 2 and "no such file" in r.stderr


def test_the_live_service_on_a_video_file_publishes_poses_at_the_files_rate(video, bus):
    s = bus.client()
    got = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: got.append((time.monotonic(), smp.payload.to_bytes())))
    child = bus.start("tracker", "koi.services.tracker", ["--source", str(video / "video.avi"),
                                                           "--calibration", str(video / "calibration.json")])
    deadline = time.monotonic() + 20
    while child.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not child.alive(), "the tracker did not exit at the end of the video"
    assert child.proc.returncode == 0, child.log_tail()
    sub.undeclare()
    poses = [decode("pose", b) for _, b in got]
    assert len(poses) >= 70 and all(p.source == "tracker" and p.k is None and p.quality is not None for p in poses)
    assert [p.seq for p in poses] == list(range(poses[0].seq, poses[0].seq + len(poses)))
    stamps = np.diff([p.stamp for p in poses])
    np.testing.assert_allclose(np.median(stamps), 0.04, atol=1e-6)  # the frames' capture times
    arrivals = np.diff([t for t, _ in got])
    assert 0.03 < np.median(arrivals) < 0.05  # published at the file's rate, not as fast as it decodes
    truth = [json.loads(line) for line in open(video / "truth.jsonl")]
    last = poses[-1]
    assert math.hypot(last.x - truth[-1]["x"], last.y - truth[-1]["y"]) < 0.012


def test_an_mjpeg_stream_on_loopback_is_tracked_and_a_dropout_is_retried(bus, tmp_path):
    """An HTTP MJPEG camera served by the test: poses flow; the camera goes away for a while
    (connections refused, the stream cut): the tracker keeps running, says `retrying` in its info,
    and tracks again when it is back."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    import cv2

    from koi.services.tracker.render import Renderer, default_calibration
    from tests.integration.test_services import info_of, wait_for

    cal = default_calibration((640, 360))
    cal.save(tmp_path / "cal.json")
    ren = Renderer(cal, seed=1)
    frames = [cv2.imencode(".jpg", ren.render(1.0 + 0.004 * i, 1.0, 0.0, t=0.04 * i))[1].tobytes() for i in range(50)]
    up = threading.Event()
    up.set()

    class Camera(BaseHTTPRequestHandler):
        def do_GET(self):
            if not up.is_set():
                self.send_error(503)
                return
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            try:
                i = 0
                while up.is_set():
                    f = frames[i % len(frames)]
                    self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(f) + f + b"\r\n")
                    i += 1
                    time.sleep(0.04)
            except (BrokenPipeError, ConnectionResetError):
                pass

        def log_message(self, *args):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Camera)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        s = bus.client()
        got = []
        s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: got.append(decode("pose", smp.payload.to_bytes())))
        bus.start("tracker", "koi.services.tracker", ["--source", f"http://127.0.0.1:{srv.server_address[1]}/cam.mjpg",
                                                       "--calibration", str(tmp_path / "cal.json")])
        bus.wait_alive(s, {"tracker"})
        assert wait_for(lambda: len(got) >= 20, 15)
        assert abs(got[-1].y - 1.0) < 0.01 and got[-1].source == "tracker"
        up.clear()  # the camera goes away
        assert wait_for(lambda: info_of(s, "tracker").state["state"] == "retrying", 10)
        n = len(got)
        up.set()
        assert wait_for(lambda: info_of(s, "tracker").state["state"] == "up" and len(got) > n + 10, 20)
        info = info_of(s, "tracker")
        assert info.counters["source.dropouts"] >= 1 and info.counters["detections"] >= 30
    finally:
        srv.shutdown()


def test_the_synthetic_camera_renders_the_sims_truth_and_the_tracker_publishes_the_pose(bus):
    """sim --truth (physics fish, real time) -> truth with joints -> synthetic camera -> tracker ->
    pose: nothing but the tracker publishes pose, and its poses follow the truth within a few mm."""
    from koi.proto import Reset

    s = bus.client()
    truth, poses = [], []
    s.declare_subscriber(KEYS.fish("fish1", "truth"), lambda smp: truth.append(decode("pose", smp.payload.to_bytes())))
    s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: poses.append(decode("pose", smp.payload.to_bytes())))
    bus.start("sim", "koi.services.sim", ["--engine", "physics", "--truth", "--failsafe-s", "0"])
    bus.start("tracker", "koi.services.tracker", ["--source", "synthetic:640x360"])
    bus.wait_alive(s, {"sim", "tracker"})
    from koi.proto import encode

    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, 1.0, 1.0, 0.3)))
    from tests.integration.test_services import wait_for

    assert wait_for(lambda: len(poses) >= 40, 20)
    assert all(p.source == "tracker" for p in poses)  # the sim sends nothing on pose
    assert truth and all(t.source == "sim" and t.joints is not None and len(t.joints) == 3 for t in truth)
    by_stamp = {round(t.stamp, 6): t for t in truth}
    matched = [(p, by_stamp[round(p.stamp, 6)]) for p in poses if round(p.stamp, 6) in by_stamp]
    assert len(matched) >= 30
    err = [math.hypot(p.x - t.x, p.y - t.y) for p, t in matched]
    assert np.median(err) < 0.008, err
    assert max(abs(math.remainder(p.yaw - t.yaw, 2 * math.pi)) for p, t in matched[5:]) < math.radians(5)


def test_sim_truth_camera_tracker_guidance_policy_loop_runs_an_episode(bus):
    """The lab without hardware through the camera: physics fish -> truth -> synthetic camera ->
    tracker -> guidance (step clock) -> policy (LOS) -> sim; a line is followed to its end."""
    from koi.services.up.driver import Driver

    bus.start("sim", "koi.services.sim", ["--engine", "physics", "--truth"])
    bus.start("tracker", "koi.services.tracker", ["--source", "synthetic:640x360"])
    bus.start("guidance", "koi.services.guidance", ["--step-clock"])
    bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"sim", "tracker", "guidance", "policy"})
    poses = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: poses.append(decode("pose", smp.payload.to_bytes())))
    driver = Driver(s, KEYS, "fish1")
    driver.send_path("line", [[0.4, 1.0], [1.8, 1.0]])
    log = driver.run_episode(1, (0.45, 1.05, 0.0), progress_timeout=10.0)
    sub.undeclare()
    driver.close()
    assert log.done is not None and log.done.reason == "end_of_path", log.done
    assert poses and {p.source for p in poses} == {"tracker"} and all(p.k is None for p in poses)
    assert max(p.x for p in poses) > 1.6
