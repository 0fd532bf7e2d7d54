"""Recording with real processes: round trip over the bus, SIGKILL safety, replay timing, replay
reproducing the services, and koi up --record with koi report."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from koi.proto import Keys, Pose, decode, encode
from koi.services.record.mcapfile import McapSink, Recording
from koi.services.record.replay import replay
from koi.services.runtime import query_info
from koi.services.runtime.bus import declare_publisher
from tests.services.record.test_mcapfile import sample_messages

KEYS = Keys()


def start_recorder(bus, out, *extra):
    child = bus.start("record", "koi.services.record", ["--out", str(out), *extra])
    s = bus.client()
    bus.wait_alive(s, {"record"})
    time.sleep(0.3)  # its subscription reaches the router
    return child, s


def test_every_type_round_trips_through_the_recorder(bus, tmp_path):
    out = tmp_path / "r.mcap"
    child, s = start_recorder(bus, out)
    msgs = sample_messages()
    for key, _, msg in msgs:
        s.put(key, encode(msg))
        time.sleep(0.02)
    s.put("koi/fish1/pose", b"\xc1 not msgpack")  # recorded as it came: a recording keeps what was on the bus
    time.sleep(0.5)
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(10) == 0
    rec = Recording(out)
    assert rec.has_footer and not rec.truncated
    got = list(rec.messages())
    assert [m.payload for m in got] == [encode(m) for _, _, m in msgs] + [b"\xc1 not msgpack"]
    for m, (key, kind, msg) in zip(got, msgs):
        assert (m.topic, m.type) == (key, kind) and m.decode() == msg
        if hasattr(msg, "stamp"):
            assert m.publish_time == pytest.approx(msg.stamp, abs=1e-6)
        assert m.log_time >= m.publish_time - 5 or not hasattr(msg, "stamp")
    sess = rec.session()
    assert sess["complete"] is True and sess["prefix"] == "koi" and sess["paths"] == {"p1": [[0.3, 1.0], [2.7, 1.0]]}
    assert {k.split("/")[0] for k in sess["services"]} >= {"router", "record"}
    assert sess["policies"] == ["los/1"] and sess["counters"]["written"] == len(msgs) + 1


def test_sigkill_loses_at_most_the_last_second(bus, tmp_path, koi):
    out = tmp_path / "k.mcap"
    child, s = start_recorder(bus, out)
    pub = declare_publisher(s, "koi/fish1/pose")
    stop = threading.Event()
    sent = []

    def publish():
        i = 0
        while not stop.is_set():
            i += 1
            t = time.time()
            pub.put(encode(Pose("fish1", i, t, 1.0, 1.0, 0.0, "sim")))
            sent.append(t)
            time.sleep(0.005)

    th = threading.Thread(target=publish)
    th.start()
    time.sleep(2.5)
    t_kill = time.time()
    os.kill(child.proc.pid, signal.SIGKILL)
    time.sleep(0.3)
    stop.set()
    th.join()
    child.proc.wait(5)
    rec = Recording(out)
    assert not rec.has_footer
    got = list(rec.messages())
    assert got, "nothing readable"
    lost = t_kill - got[-1].log_time
    assert lost < 1.0, f"lost {lost:.2f} s of data"
    seqs = [decode("pose", m.payload).seq for m in got]
    assert seqs == list(range(1, len(seqs) + 1))  # every message up to there, in order
    p = koi("recover", str(out), "--out", str(tmp_path / "fixed.mcap"))
    assert p.returncode == 0, p.stderr
    fixed = Recording(tmp_path / "fixed.mcap")
    assert fixed.has_footer and len(list(fixed.messages())) == len(got)


def synthetic(path, n: int, dt: float):
    """A recording of n poses on koi/fish1/pose, dt seconds apart (seq 1..n)."""
    sink = McapSink(path, KEYS)
    t0 = 1_700_000_000.0
    for i in range(n):
        p = Pose("fish1", i + 1, t0 + dt * i, 1.0, 1.0, 0.0, "sim")
        sink.add("koi/fish1/pose", encode(p), int(p.stamp * 1e9), int(p.stamp * 1e9), i + 1)
    sink.close()
    return Recording(path)


def test_replay_keeps_order_and_rate(bus, tmp_path):
    rec = synthetic(tmp_path / "syn.mcap", 50, 0.02)
    s = bus.client()
    for rate, expected in ((1.0, 0.98), (10.0, 0.098)):
        got = []
        sub = s.declare_subscriber("koi/fish1/pose", lambda smp: got.append((time.perf_counter(), decode("pose", smp.payload.to_bytes()).seq)))
        time.sleep(0.3)
        pub_session = bus.client()
        time.sleep(0.5)  # as koi replay --wait: let the new session learn the subscribers' interest
        out = replay(pub_session, rec, rate=rate)
        time.sleep(0.3)
        sub.undeclare()
        assert out["messages"] == 50
        assert [q for _, q in got] == list(range(1, 51))
        span = got[-1][0] - got[0][0]
        assert abs(span - expected) < 0.25 * expected + 0.05, (rate, span)


def test_replay_reproduces_the_services(tmp_path, koi, bus):
    """Replay only the inputs of a recorded run (path, reset, pose) into a fresh guidance and policy:
    the observations and actions they produce equal the recorded ones, except stamp and seq."""
    p = koi("up", "--sim", "--episodes", "2", "--record", "--seed", "3", "--out", str(tmp_path / "up"), "--no-plots")
    assert p.returncode == 0, p.stderr
    rec = Recording(tmp_path / "up" / "session.mcap")
    recorded = {"obs": [], "action": []}
    for m in rec.messages(["koi/*/obs", "koi/*/action"]):
        recorded[m.type].append(m.decode())
    assert len(recorded["obs"]) > 40
    bus.start("guidance", "koi.services.guidance")
    bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"guidance", "policy"})
    got = {"obs": [], "action": []}
    subs = [s.declare_subscriber(f"koi/fish1/{t}", (lambda t: lambda smp: got[t].append(decode(t, smp.payload.to_bytes())))(t))
            for t in ("obs", "action")]
    player = bus.client()
    time.sleep(0.5)  # as koi replay --wait
    # Each episode as the task setter ran it: its path, then (once guidance holds it) its reset and
    # poses at the recorded pace. Messages of different keys are not ordered among themselves on
    # the way in (replay.py), and the lockstep session put its next path a millisecond after the
    # last pose of a run, so one replay of everything would leave that order to the machine's load.
    t_first = rec.time_range()[0]
    paths = [(m.log_time, m.decode()) for m in rec.messages(["koi/*/path"])]
    n = 0
    for i, (t_path, path) in enumerate(paths):
        t_next = paths[i + 1][0] if i + 1 < len(paths) else None
        at = t_path - t_first
        n += replay(player, rec, keys=["koi/*/path"], start=at - 1e-6, end=at + 1e-6)["messages"]
        deadline = time.time() + 10
        while query_info(s, "koi/svc/guidance/*/info")[0].state["path_id"] != path.id and time.time() < deadline:
            time.sleep(0.02)
        n += replay(player, rec, rate=1.0, keys=["koi/*/reset", "koi/*/pose"], start=at - 1e-6,
                    end=None if t_next is None else t_next - t_first - 1e-6)["messages"]
        deadline = time.time() + 15
        while not any(o.done and o.path_id == path.id for o in got["obs"]) and time.time() < deadline:
            time.sleep(0.02)
    time.sleep(0.3)
    for sub in subs:
        sub.undeclare()
    assert n > 40

    def strip(msgs):
        return [{k: v for k, v in vars(m).items() if k not in ("stamp", "seq")} for m in msgs]

    assert strip(got["obs"]) == strip(recorded["obs"])
    assert strip(got["action"]) == strip(recorded["action"])


def test_up_record_and_report(tmp_path, koi):
    p = koi("up", "--sim", "--episodes", "2", "--record", "--out", str(tmp_path / "up"), "--no-plots")
    assert p.returncode == 0, p.stderr
    p = koi("report", str(tmp_path / "up" / "session.mcap"), "--out", str(tmp_path / "rep"))
    assert p.returncode == 0, p.stderr
    page = (tmp_path / "rep" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 6 and "run 1" in page
    doc = json.loads((tmp_path / "rep" / "report.json").read_text())
    metrics = json.loads((tmp_path / "up" / "metrics.json").read_text())["episodes"]
    for r, e in zip(doc["runs"], metrics):
        assert (r["e_bar"], r["e_max"], r["k_o"], r["reason"]) == (e["e_bar"], e["e_max"], e["k_o"], e["reason"])
    # a styled page with the date, the duration and an overall summary
    import re

    assert "<style>" in page and re.search(r"Recorded \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC, [\d.]+ s long", page)
    assert doc["summary"]["runs"] == 2 and doc["summary"]["e_bar"] == pytest.approx(
        sum(e["e_bar"] for e in metrics) / 2) and "mean e_bar" in page and doc["duration_s"] > 0
    p = koi("report", str(tmp_path / "nope.mcap"))
    assert p.returncode == 2 and "cannot read" in p.stderr


def test_rotation_by_size(bus, tmp_path):
    out = tmp_path / "rot.mcap"
    child, s = start_recorder(bus, out, "--rotate-mb", "0.02")
    pub = declare_publisher(s, "koi/fish1/pose")
    for i in range(1500):
        pub.put(encode(Pose("fish1", i + 1, time.time(), 1.0, 1.0, 0.0, "sim")))
        if i % 100 == 0:
            time.sleep(0.05)
    time.sleep(1.0)
    child.proc.send_signal(signal.SIGTERM)
    assert child.proc.wait(10) == 0
    files = [out] + sorted(tmp_path.glob("rot-*.mcap"))
    assert len(files) >= 3 and files[0] == out and files[1].name == "rot-001.mcap"
    seqs = []
    for f in files:
        rec = Recording(f)
        assert rec.has_footer and rec.session()["complete"] is True
        seqs += [decode("pose", m.payload).seq for m in rec.messages()]
    assert seqs == list(range(1, 1501))


def test_replay_pauses_on_the_space_bar(bus, tmp_path):
    """Attached to a terminal, space pauses the replay and space again resumes it."""
    import pty
    import subprocess
    import sys

    f = synthetic(tmp_path / "long.mcap", 100, 0.05).path
    s = bus.client()
    got = []
    sub = s.declare_subscriber("koi/fish1/pose", lambda smp: got.append(time.perf_counter()))
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "replay", str(f), "--connect", bus.endpoint],
                            stdin=slave, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.close(slave)
    deadline = time.time() + 20
    while len(got) < 20 and time.time() < deadline:
        time.sleep(0.02)
    os.write(master, b" ")
    time.sleep(0.3)
    n_paused = len(got)
    time.sleep(1.0)
    assert len(got) == n_paused, "messages kept coming while paused"
    os.write(master, b" ")
    assert proc.wait(20) == 0, proc.stderr.read().decode()
    sub.undeclare()
    os.close(master)
    assert len(got) == 100
    err = proc.stderr.read().decode()
    assert "paused" in err and "resumed" in err


def test_replay_under_another_prefix_and_a_time_window(bus, tmp_path):
    rec = synthetic(tmp_path / "syn.mcap", 40, 0.01)
    s = bus.client()
    got = []
    sub = s.declare_subscriber("lab2/fish1/pose", lambda smp: got.append(decode("pose", smp.payload.to_bytes()).seq))
    player = bus.client()
    time.sleep(0.5)
    out = replay(player, rec, fast=True, prefix="lab2", start=0.1, end=0.195)
    time.sleep(0.3)
    sub.undeclare()
    assert out["messages"] == 10 and got == list(range(11, 21))


def test_experiment_fits_a_recorded_session(tmp_path, koi):
    p = koi("up", "--sim", "--episodes", "2", "--record", "--out", str(tmp_path / "up"), "--no-plots")
    assert p.returncode == 0, p.stderr
    p = koi("experiment", "--from", str(tmp_path / "up" / "session.mcap"), "--out", str(tmp_path / "exp"))
    assert p.returncode == 0, p.stderr
    from koi.services.sim.surrogate import SurrogateModel

    fitted = SurrogateModel.load(tmp_path / "exp" / "surrogate.json")
    paper = SurrogateModel.default()
    assert fitted.ramp_base == pytest.approx(1.15, abs=1e-6)
    seen = np.array(fitted.extra["fit"]["unobserved"]).reshape(-1, 2)
    mask = np.ones((7, 2), dtype=bool)
    for m, t in seen:
        mask[m, t] = False
    assert mask.any()
    np.testing.assert_allclose(fitted.D[mask], paper.D[mask], atol=1e-9)
    np.testing.assert_allclose(fitted.A[mask], paper.A[mask], atol=1e-12)


def test_a_restarted_recorder_keeps_the_previous_recording_whole(bus, tmp_path):
    """Compose restarts the recorder with the same --out: the first file stays as it was and the
    second session goes to the next free number."""
    out = tmp_path / "session.mcap"
    for run in (1, 2):
        child, s = start_recorder(bus, out)
        pub = declare_publisher(s, "koi/fish1/pose")
        for i in range(20):
            pub.put(encode(Pose("fish1", i + 1, time.time(), float(run), 1.0, 0.0, "sim")))
        time.sleep(0.5)
        child.proc.send_signal(signal.SIGTERM)
        assert child.proc.wait(10) == 0
        bus.children.remove(child)
    first, second = Recording(out), Recording(tmp_path / "session-001.mcap")
    for rec, run in ((first, 1.0), (second, 2.0)):
        assert rec.has_footer and not rec.truncated
        poses = [m.decode() for m in rec.messages(["**/pose"])]
        assert [p.seq for p in poses] == list(range(1, 21)) and {p.x for p in poses} == {run}


def test_replay_excludes_and_steps_from_a_paused_start(bus, tmp_path):
    """--exclude drops a channel; --start-paused publishes nothing until told; SIGUSR2 publishes one
    message at a time; SIGUSR1 resumes."""
    import subprocess
    import sys

    sink = McapSink(tmp_path / "two.mcap", KEYS)
    t0 = 1_700_000_000.0
    for i in range(30):
        p = Pose("fish1", i + 1, t0 + 0.02 * i, 1.0, 1.0, 0.0, "sim")
        sink.add("koi/fish1/pose", encode(p), int(p.stamp * 1e9), int(p.stamp * 1e9), i + 1)
        sink.add("koi/fish2/pose", encode(Pose("fish2", i + 1, p.stamp, 2.0, 1.0, 0.0, "sim")), int(p.stamp * 1e9) + 1,
                 int(p.stamp * 1e9), i + 1)
    sink.close()
    s = bus.client()
    got = []
    sub = s.declare_subscriber("koi/*/pose", lambda smp: got.append(decode("pose", smp.payload.to_bytes())))
    proc = subprocess.Popen([sys.executable, "-m", "koi.services.cli", "replay", str(tmp_path / "two.mcap"),
                             "--connect", bus.endpoint, "--start-paused", "--exclude", "koi/fish2/**"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(2.0)
    assert got == []  # paused from the start
    for _ in range(3):
        proc.send_signal(signal.SIGUSR2)
        time.sleep(0.4)
    assert [p.seq for p in got] == [1, 2, 3]
    proc.send_signal(signal.SIGUSR1)
    assert proc.wait(20) == 0
    time.sleep(0.3)
    sub.undeclare()
    assert [p.seq for p in got] == list(range(1, 31)) and {p.fish for p in got} == {"fish1"}
    assert "step: koi/fish1/pose" in proc.stderr.read().decode()


def test_replay_loop_memory_is_bounded(bus, tmp_path, monkeypatch):
    """A looping replay keeps at most LATENESS_KEPT lateness figures, however long it runs."""
    from koi.services.record import replay as replay_mod

    monkeypatch.setattr(replay_mod, "LATENESS_KEPT", 50)
    rec = synthetic(tmp_path / "syn.mcap", 40, 0.0005)
    player = bus.client()
    stop = threading.Event()
    threading.Timer(3.0, stop.set).start()
    out = replay_mod.replay(player, rec, rate=1.0, loop=True, stop=stop, settle=0.1)
    assert out["messages"] > 200 and len(out["lateness"]) == 50
