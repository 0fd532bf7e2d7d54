"""Services as real processes: a test's own client replacing the policy, garbage on every key,
`koi status` and `koi echo`, and the sim's real-time mode."""

import json
import threading
import time

import msgpack
import pytest

from koi.proto import Action, Keys, Path, Reset, decode, encode
from koi.services.guidance.curves import episode_curve
from koi.services.guidance.follower import Follower
from koi.services.loop import run_episode
from koi.services.policy.los import LOSPolicy
from koi.services.sim.surrogate import SurrogateModel
from koi.services.runtime import query_info
from koi.services.runtime.bus import declare_publisher
from koi.services.tools.status import collect

KEYS = Keys()


def info_of(session, service):
    infos = query_info(session, f"koi/svc/{service}/*/info")
    assert infos, f"no info from {service}"
    return infos[0]


def wait_for(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_own_client_replaces_the_policy(bus):
    """Router, sim and guidance by hand; the test is the policy (LOS, in its own code) and the
    task setter. The poses match the in-process loop exactly."""
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    bus.start("guidance", "koi.services.guidance")
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance"})
    P, start = episode_curve("bezier6", 21, 0)
    policy = LOSPolicy()
    model = SurrogateModel.default()
    poses, lefts, done = {}, {}, threading.Event()
    act_pub = declare_publisher(s, KEYS.fish("fish1", "action"))

    def on_obs(sample):
        o = decode("obs", sample.payload.to_bytes())
        lefts[o.k] = o.s_left
        if o.done:
            done.set()
            return
        if o.k == 0:
            policy.reset()
        m = policy.act(o.t_a, o.v, o.d, o.alpha, o.beta)
        act_pub.put(encode(Action("fish1", o.run, o.k, time.time(), m, float(model.X[m]), "test/1")))

    def on_pose(sample):
        p = decode("pose", sample.payload.to_bytes())
        poses[p.k] = (p.x, p.y, p.yaw)

    subs = [s.declare_subscriber(KEYS.fish("fish1", "obs"), on_obs), s.declare_subscriber(KEYS.fish("fish1", "pose"), on_pose)]
    s.put(KEYS.fish("fish1", "path"), encode(Path("fish1", "mine", P.tolist())))
    assert wait_for(lambda: info_of(s, "guidance").state["path_id"] == "mine")
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, *start)))
    assert done.wait(20), "run did not finish"
    ref = run_episode(model, P, start, LOSPolicy())
    expected = [(st["x"], st["y"], st["yaw"]) for st in ref["steps"]]
    assert [poses[k] for k in range(len(ref["steps"]))] == expected
    follower = Follower(P)  # each obs carries s_left, the arc length to the path's end
    assert [lefts[k] for k in range(len(expected))] == [follower.observe(1, k, *p).s_left for k, p in enumerate(expected)]
    assert lefts[len(expected) - 1] == 0.0
    # the same run number again starts afresh
    done.clear()
    poses.clear()
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, *start)))
    assert done.wait(20), "the repeated run did not finish"
    assert [poses[k] for k in range(len(ref["steps"]))] == expected
    for sub in subs:
        sub.undeclare()


GARBAGE = [b"", b"\xc1\xc1", b"garbage", msgpack.packb([1, 2, 3]), msgpack.packb({"schema": 1}),
           msgpack.packb({"schema": 1, "fish": "fish1", "run": "one", "x": 0, "y": 0, "yaw": 0})]


def test_garbage_is_counted_and_dropped(bus):
    for name in ("sim", "guidance", "policy"):
        bus.start(name, f"koi.services.{name}", ["--lockstep"] if name == "sim" else [])
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance", "policy"})
    for topic in ("pose", "obs", "action", "path", "reset"):
        for g in GARBAGE:
            s.put(KEYS.fish("fish1", topic), g)
    expected = {"sim": ("reset", "action"), "guidance": ("path", "pose"), "policy": ("obs",)}
    for service, topics in expected.items():
        assert wait_for(lambda: all(info_of(s, service).counters.get(f"dropped.{t}", 0) == len(GARBAGE) for t in topics)), \
            info_of(s, service).counters
    for c in bus.children:
        assert c.alive(), c.log_tail()
    # and they still work: a valid reset gives pose 0
    got, encodings = [], []

    def on_pose(smp):
        got.append(decode("pose", smp.payload.to_bytes()))
        encodings.append(str(smp.encoding))

    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), on_pose)
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 3, 1.0, 1.0, 0.0)))  # no encoding: still taken
    assert wait_for(lambda: got and got[0].k == 0 and got[0].run == 3)
    sub.undeclare()
    assert encodings[0] == "application/msgpack"  # what Koi's publishers say they send
    log = (bus.log_dir / "guidance.log").read_text()
    assert "dropped bad pose" in log and "Traceback" not in log


def test_status_and_echo(bus, koi):
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    s = bus.client()
    bus.wait_alive(s, {"sim", "router"})
    for _ in range(3):  # a liveliness query can come back empty on a loaded machine (CI: once); ask again
        rows = collect(s, KEYS)
        if {r["service"] for r in rows} >= {"sim", "router"}:
            break
    assert {r["service"] for r in rows} >= {"sim", "router"}
    p = koi("status", "--connect", bus.endpoint)
    assert p.returncode == 0 and "sim" in p.stdout and "router" in p.stdout, p.stderr
    p = koi("status", "--connect", bus.endpoint, "--json")
    assert {r["service"] for r in json.loads(p.stdout)} >= {"sim", "router"}
    p = koi("status", "--connect", bus.endpoint, "--require", "sim", "--require", "router")
    assert p.returncode == 0, p.stderr
    p = koi("status", "--connect", bus.endpoint, "--require", "sim", "--require", "radio", "--require", "tracker")
    assert p.returncode == 1 and "not alive under koi/svc: radio, tracker" in p.stderr

    import subprocess
    import sys

    echo = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "echo", "koi/fish1/pose", "--count", "1",
                             "--timeout", "20", "--connect", bus.endpoint], stdout=subprocess.PIPE, text=True)

    def reset_until_echoed():
        while echo.poll() is None:
            s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 4, 1.0, 1.0, 0.5)))
            time.sleep(0.2)

    threading.Thread(target=reset_until_echoed, daemon=True).start()
    out, _ = echo.communicate(timeout=30)
    line = json.loads(out.splitlines()[0])
    assert line["key"] == "koi/fish1/pose" and line["type"] == "pose"
    assert line["msg"]["run"] == 4 and line["msg"]["k"] == 0 and line["msg"]["yaw"] == 0.5


def test_no_router_is_a_clear_error(koi):
    from koi.services.up.procs import free_port

    port = free_port()
    p = koi("status", "--connect", f"tcp/127.0.0.1:{port}", timeout=60)
    assert p.returncode == 2 and "cannot open a zenoh session" in p.stderr and "Traceback" not in p.stderr
    assert f"koi router --listen tcp/127.0.0.1:{port}" in p.stderr  # says what to start


def test_realtime_sim_publishes_25_hz_and_steps_every_h(bus):
    bus.start("sim", "koi.services.sim", ["--failsafe-s", "0"])  # no policy here: keep swimming
    s = bus.client()
    bus.wait_alive(s, {"sim"})
    poses = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: poses.append(decode("pose", smp.payload.to_bytes())))
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 9, 1.0, 1.0, 0.0)))
    time.sleep(2.2)
    sub.undeclare()
    ks = [p for p in poses if p.k is not None]
    assert [p.k for p in ks][:5] == [0, 1, 2, 3, 4]
    assert all(p.t == pytest.approx(p.k * 0.5) for p in ks)
    between = [p for p in poses if p.k is None and p.t < 2.0]
    assert 44 <= len(between) <= 48  # 25 Hz frames, minus those that fall on a step boundary
    stamps = [p.stamp for p in ks[:5]]
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert all(abs(g - 0.5) < 0.1 for g in gaps), gaps
    assert all(p.x > 1.0 for p in poses[1:])  # it swims (u = 0 before any action)


def test_step_clock_guidance_numbers_steps_itself(bus):
    """With --step-clock, guidance ignores the poses' k and takes the latest pose every h."""
    bus.start("sim", "koi.services.sim", ["--failsafe-s", "0"])  # no policy here: keep swimming
    bus.start("guidance", "koi.services.guidance", ["--step-clock"])
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance"})
    obs = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "obs"), lambda smp: obs.append((time.time(), decode("obs", smp.payload.to_bytes()))))
    poses = {}
    pose_sub = s.declare_subscriber(KEYS.fish("fish1", "pose"),
                                    lambda smp: poses.setdefault(decode("pose", smp.payload.to_bytes()).seq, 1))
    s.put(KEYS.fish("fish1", "path"), encode(Path("fish1", "line", [[0.3, 1.0], [2.7, 1.0]])))
    assert wait_for(lambda: info_of(s, "guidance").state["path_id"] == "line")
    t_reset = time.time()
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 2, 0.5, 0.9, 0.0)))
    time.sleep(1.8)
    sub.undeclare()
    pose_sub.undeclare()
    # each obs names the pose it was made from, one of the sim's frames
    assert obs and all(o.pose_seq in poses for _, o in obs), ([o.pose_seq for _, o in obs], sorted(poses))
    firsts = {}
    for t, o in obs:  # without a policy guidance sends each obs again after 0.5 s: same seq, keep the first
        firsts.setdefault(o.seq, (t, o))
    obs = sorted(firsts.values(), key=lambda item: item[1].seq)
    ks = [o.k for _, o in obs]
    assert ks[:3] == [0, 1, 2] and all(o.run == 2 for _, o in obs)
    # obs 0 comes with the first pose after the reset; from then on the clock ticks every h from
    # the reset: obs k arrives k h after it, late by no more than a delivery on a busy machine
    late = [t - t_reset - o.k * 0.5 for t, o in obs]
    assert len(late) >= 3 and 0.0 < late[0] <= 0.6 and all(-0.05 < x < 0.25 for x in late[1:]), late
    # obs 0 is the first pose stamped at or after guidance heard the reset: the sim's reset pose
    # (d = 0.1 exactly) or, when the sim stamped that one before guidance heard the reset, the next
    # 25 Hz frame, 40 ms on (the fish has moved well under 10 um sideways)
    assert obs[0][1].d == pytest.approx(0.1, abs=1e-5) and obs[1][1].v > 0.0


def test_realtime_loop_equals_lockstep(tmp_path, koi):
    """In real time the sim steps on its clock with the action in force; with actions arriving
    well within h, the run is the same as in lockstep."""
    args = ["up", "--sim", "--episodes", "1", "--curve", "line", "--seed", "2", "--no-plots"]
    a = koi(*args, "--out", str(tmp_path / "lock"))
    b = koi(*args, "--realtime", "--out", str(tmp_path / "rt"))
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert (tmp_path / "lock" / "metrics.json").read_text() == (tmp_path / "rt" / "metrics.json").read_text()
    run = json.loads((tmp_path / "rt" / "run.json").read_text())
    assert run["loop_s"] > 0.5 * (run["steps"] - 1)  # it really ran at h = 0.5 s per step
