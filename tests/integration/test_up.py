"""`koi up --sim` with real processes over Zenoh: its outputs, its determinism, its errors."""

import json

import numpy as np
import pytest

from koi.services.loop import run_episode
from koi.services.policy.los import LOSPolicy
from koi.services.sim.surrogate import SurrogateModel

# its module fixture is built once: under xdist (--dist loadgroup) the whole module runs on one worker
pytestmark = pytest.mark.xdist_group("up_run")


@pytest.fixture(scope="module")
def up_run(tmp_path_factory):
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("up")
    p = subprocess.run([sys.executable, "-m", "koi.services.cli", "up", "--sim", "--episodes", "3", "--seed", "5",
                        "--out", str(out)], capture_output=True, text=True, timeout=180)
    return p, out


def test_up_writes_its_outputs(up_run):
    p, out = up_run
    assert p.returncode == 0, p.stderr
    assert "Table 2" in p.stdout and "degree 10" in p.stdout
    doc = json.loads((out / "metrics.json").read_text())
    assert [e["curve"]["degree"] for e in doc["episodes"]] == [6, 10, 8]
    for e in doc["episodes"]:
        steps = e["steps"]
        assert [s["k"] for s in steps] == list(range(len(steps)))
        assert set(steps[0]) == {"k", "x", "y", "yaw", "v", "d", "alpha", "beta", "reward", "m", "u"}
        assert steps[-1]["m"] is None and steps[-1]["u"] is None
        assert all(0 <= s["m"] <= 6 for s in steps[:-1])
        assert e["reason"] in ("end_of_path", "off_path", "time_limit")
        assert e["e_max"] >= e["e_bar"] >= 0
    for i in range(3):
        png = (out / f"episode_{i:03d}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 5 and set(run["services"]) >= {"sim", "guidance", "policy", "router"}
    assert run["services"]["sim"]["config"]["lockstep"] is True
    assert (out / "table.txt").read_text().strip() in p.stdout


def test_up_equals_the_in_process_loop(up_run):
    """The distributed loop produces exactly what the same cores produce in one process."""
    _, out = up_run
    doc = json.loads((out / "metrics.json").read_text())
    model = SurrogateModel.default()
    for e in doc["episodes"]:
        st = e["start"]
        ref = run_episode(model, np.array(e["curve"]["control_points"]), (st["x"], st["y"], st["yaw"]), LOSPolicy())
        assert json.loads(json.dumps(ref)) == e


def test_up_with_the_mpc_equals_the_in_process_loop(tmp_path, koi):
    """`koi up --policy mpc`: the policy service takes the pose and the path off the bus and decides
    exactly as the MPC in one process (no step left to the LOS stand-in)."""
    from koi.services.policy.mpc import MPCPolicy

    p = koi("up", "--sim", "--policy", "mpc", "--episodes", "2", "--seed", "3", "--out", str(tmp_path), "--no-plots")
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "metrics.json").read_text())
    model = SurrogateModel.default()
    for e in doc["episodes"]:
        st = e["start"]
        ref = run_episode(model, np.array(e["curve"]["control_points"]), (st["x"], st["y"], st["yaw"]), MPCPolicy(model))
        assert json.loads(json.dumps(ref)) == e
    counters = json.loads((tmp_path / "run.json").read_text())
    text = json.dumps(counters)
    assert "nopose.obs" not in text and "nopath.obs" not in text


def test_same_seed_same_metrics(up_run, tmp_path, koi):
    _, out = up_run
    p = koi("up", "--sim", "--episodes", "3", "--seed", "5", "--out", str(tmp_path), "--no-plots")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "metrics.json").read_bytes() == (out / "metrics.json").read_bytes()


def test_up_fails_clearly(tmp_path, koi):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = koi("up", "--sim", "--port", str(port), "--out", str(tmp_path / "a"))
    assert p.returncode != 0 and f"port {port}" in p.stderr and "in use" in p.stderr
    p = koi("up", "--out", str(tmp_path / "b"))
    assert p.returncode == 2 and "--sim" in p.stderr
    bad = tmp_path / "path.json"
    bad.write_text('{"control_points": [[0, 0]]}')
    p = koi("up", "--sim", "--path", str(bad), "--out", str(tmp_path / "c"))
    assert p.returncode == 2 and "at least 2" in p.stderr and "Traceback" not in p.stderr


def test_up_with_a_path_file(tmp_path, koi):
    f = tmp_path / "line.json"
    f.write_text(json.dumps({"control_points": [[0.3, 1.0], [1.5, 1.2], [2.7, 1.0]]}))
    p = koi("up", "--sim", "--episodes", "1", "--path", str(f), "--out", str(tmp_path / "o"), "--no-plots")
    assert p.returncode == 0, p.stderr
    e = json.loads((tmp_path / "o" / "metrics.json").read_text())["episodes"][0]
    assert e["curve"]["control_points"] == [[0.3, 1.0], [1.5, 1.2], [2.7, 1.0]] and e["reached_end"]


def test_a_service_that_dies_is_reported(tmp_path, koi):
    bad = tmp_path / "model.json"
    bad.write_text('{"schema": 1}')
    p = koi("up", "--sim", "--model", str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 1
    assert "exited with status 2" in p.stderr and "h must be a positive number" in p.stderr


def test_up_on_the_physics_fish_through_the_camera(tmp_path, koi):
    """The whole loop over Zenoh on the physics engine: the sim publishes camera-sim poses and
    the episode runs to its end; the same seed gives the same metrics (the camera is seeded)."""
    import json

    out = tmp_path / "phys"
    p = koi("up", "--sim", "--engine", "physics", "--episodes", "2", "--seed", "3", "--out", str(out), "--no-plots",
            "--record", timeout=180)
    assert p.returncode == 0, p.stderr
    for ep in json.loads((out / "metrics.json").read_text())["episodes"]:
        assert ep["reached_end"] and 0.005 < ep["e_bar"] < 0.2
    from koi.services.record.mcapfile import Recording

    rec = Recording(str(out / "session.mcap"))
    sources = {m.decode().source for m in rec.messages(["**/pose"])}
    assert sources == {"camera-sim"}
    # seq is per publisher and key: two episodes' paths and resets are numbered 1, 2 on each key
    assert rec.session()["counters"].get("lost.seq", 0) == 0
    assert [m.decode().seq for m in rec.messages(["**/reset"])] == [1, 2]
    run_doc = json.loads((out / "run.json").read_text())
    assert "physics" in json.dumps(run_doc)
    p = koi("up", "--sim", "--fish-model", str(out / "metrics.json"), "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "--fish-model needs --engine physics" in p.stderr


def _pids(keep) -> list[int]:
    """PIDs (from /proc) for which keep(pid) is true."""
    import os

    return [int(d) for d in os.listdir("/proc") if d.isdigit() and keep(int(d))]


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def _stat(pid: int) -> list[str]:
    """/proc/pid/stat's fields after the command name (state, ppid, ...); [] if pid is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return []


def _processes_with(text: str) -> list[int]:
    """PIDs whose command line contains text."""
    return _pids(lambda pid: text.encode() in _cmdline(pid))


def _children_of(pid: int) -> list[int]:
    """Direct children of pid."""
    return _pids(lambda c: _stat(c)[1:2] == [str(pid)])


def _running(pid: int) -> bool:
    """pid exists and is not a zombie."""
    return _stat(pid)[:1] not in ([], ["Z"])


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP", "SIGKILL"])
def test_koi_up_leaves_no_process_behind(sig, tmp_path):
    """Killed by any signal, koi up takes the router and every service with it (real time: the sim
    would otherwise go on stepping a fish nobody watches)."""
    import signal
    import subprocess
    import sys
    import time

    from koi.services.up.procs import free_port

    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "up", "--sim", "--realtime", "--episodes", "5",
                          "--port", str(port), "--out", str(tmp_path / "o"), "--no-plots"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    marker = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while len(_processes_with(marker)) < 4 and time.monotonic() < deadline:  # router, sim, guidance, policy
        time.sleep(0.2)
    children = [pid for pid in _processes_with(marker) if pid != p.pid]
    assert len(children) >= 4
    time.sleep(1.0)
    p.send_signal(getattr(signal, sig))
    p.wait(30)
    deadline = time.monotonic() + 15
    while _processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = {pid: _cmdline(pid).replace(b"\0", b" ").decode(errors="replace") for pid in _processes_with(marker)}
    for pid in left:
        os_kill = __import__("os").kill
        os_kill(pid, signal.SIGKILL)
    assert left == {}


def test_a_killed_koi_up_takes_its_second_run_with_it(tmp_path):
    """SIGKILL koi up while its comparison run (a koi up of its own, with its own router and
    services) is under way: that run and its services go too, within seconds, not when the run
    would have ended."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "up", "--sim", "--engine", "physics", "--camera",
                          "tracker", "--episodes", "1", "--curve", "line", "--out", str(out), "--no-plots"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        second = []
        while time.monotonic() < deadline and p.poll() is None:  # the second run's koi up and its 4 services
            second = [c for c in _children_of(p.pid) if str(out / "truth").encode() in _cmdline(c)]
            if second and len(_children_of(second[0])) >= 4 and (out / "truth" / "logs" / "sim.log").exists():
                break
            time.sleep(0.2)
        assert second and p.poll() is None, "the comparison run did not start"
        tree = second + _children_of(second[0])
        p.kill()
        p.wait(10)
        deadline = time.monotonic() + 8  # the second run's episode alone takes longer than this
        while any(_running(pid) for pid in tree) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [pid for pid in tree if _running(pid)]
    finally:
        if p.poll() is None:
            p.kill()
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == []


def test_up_refuses_bad_numbers_and_places(tmp_path, koi):
    for args, text in ((["--port", "99999"], "--port 99999"), (["--port", "-1"], "--port -1"),
                       (["--timeout", "0"], "--timeout 0"), (["--timeout", "-5"], "--timeout -5")):
        p = koi("up", "--sim", *args, "--out", str(tmp_path / "x"))
        assert p.returncode == 2 and text in p.stderr and "Traceback" not in p.stderr
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    p = koi("up", "--sim", "--out", str(ro / "sub" / "run"))
    ro.chmod(0o700)
    import os

    if os.geteuid() != 0:  # root writes anywhere: the check then cannot be made
        assert p.returncode == 2 and "cannot create" in p.stderr and "Traceback" not in p.stderr
    p = koi("up", "--sim", "--out", "/proc/koi-cannot-write-here")
    assert p.returncode == 2 and "cannot create" in p.stderr and "Traceback" not in p.stderr


def test_bad_files_fail_with_one_line(tmp_path, koi):
    """Non-UTF-8 JSON for every file flag, and a zero-length path checked by guidance's rule up front."""
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"control_points": [[0.3, 1.0], [2.7, 1.0]], "name": "caf\xe9"}')
    for args in (["up", "--sim", "--path", str(latin)], ["sim", "--model", str(latin)],
                 ["eval", "los", "--model", str(latin), "--out", str(tmp_path / "e")]):
        p = koi(*args)
        assert p.returncode == 2 and "not UTF-8" in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
    zero = tmp_path / "zero.json"
    zero.write_text('{"control_points": [[1.0, 1.0], [1.0, 1.0]]}')
    p = koi("up", "--sim", "--path", str(zero), "--out", str(tmp_path / "z"))
    assert p.returncode == 2 and "guidance would refuse" in p.stderr and "too short" in p.stderr


def test_up_through_the_synthetic_camera_and_the_tracker(tmp_path, koi):
    """koi up --camera tracker: sim (truth) -> synthetic camera -> tracker -> guidance (step
    clock) -> policy -> sim, in real time; the episodes reach their ends, the recorded poses are
    all the tracker's, no action is lost at the step boundaries."""
    import json

    out = tmp_path / "cam"
    p = koi("up", "--sim", "--engine", "physics", "--camera", "tracker", "--no-compare", "--episodes", "2",
            "--curve", "line", "--seed", "1", "--out", str(out), "--no-plots", "--record", timeout=180)
    assert p.returncode == 0, p.stderr
    eps = json.loads((out / "metrics.json").read_text())["episodes"]
    assert len(eps) == 2 and all(ep["reached_end"] and ep["e_bar"] < 0.2 for ep in eps)
    from koi.services.record.mcapfile import Recording

    rec = Recording(str(out / "session.mcap"))
    assert {m.decode().source for m in rec.messages(["**/pose"])} == {"tracker"}
    assert {m.decode().source for m in rec.messages(["**/truth"])} == {"sim"}
    sim = json.loads((out / "run.json").read_text())["services"]["sim"]
    assert sim["counters"].get("ignored.action", 0) == 0, sim["counters"]


def test_up_on_a_router_that_runs_already(bus, tmp_path, koi):
    """koi up --sim --connect: the compose file's processes without its router, each connecting
    to the given one; the episode runs there and run.json says the router was not started."""
    p = koi("up", "--sim", "--connect", bus.endpoint, "--episodes", "1", "--curve", "line", "--out", str(tmp_path / "o"),
            "--no-plots")
    assert p.returncode == 0, p.stderr + p.stdout
    assert "router" not in [f.stem for f in (tmp_path / "o" / "logs").iterdir()]
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["router"] == bus.endpoint and run["router_started"] is False
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["episodes"][0]["reason"] == "end_of_path"
