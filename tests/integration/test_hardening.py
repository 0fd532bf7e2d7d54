"""Bounded work for any valid-looking input, and faults: real services on loopback fed what an
outside probe sent them."""

import os
import time

import numpy as np

from koi.proto import Keys, Path, PolicyUpdate, Pose, Reset, encode
from koi.services.runtime.bus import declare_publisher
from tests.integration.test_services import info_of, wait_for

KEYS = Keys()


def test_guidance_refuses_unbounded_paths_in_microseconds_and_keeps_the_live_one(bus):
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    bus.start("guidance", "koi.services.guidance")
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance"})
    key = KEYS.fish("fish1", "path")
    paths = declare_publisher(s, key)  # reliable and blocking: nothing of the test's own is dropped
    paths.put(encode(Path("fish1", "good", [[0.3, 1.0], [1.5, 1.4], [2.7, 1.0]])))
    assert wait_for(lambda: info_of(s, "guidance").state["path_id"] == "good")
    rng = np.random.default_rng(0)
    bad = [("long", [[0.0, 0.0], [1e5, 0.0]]), ("many", [[1.0 + 1e-4 * i, 1.0] for i in range(10_000)]),
           ("random", rng.uniform(0, 2, (100, 2)).tolist()), ("outside", [[0.0, 0.0], [3.9, 1.0]]),
           ("zero", [[1.0, 1.0], [1.0, 1.0]])]
    t0 = time.monotonic()
    for name, pts in bad:
        paths.put(encode(Path("fish1", name, pts)))
    assert wait_for(lambda: info_of(s, "guidance").counters.get("dropped.path", 0) == len(bad), 10), \
        info_of(s, "guidance").counters
    assert time.monotonic() - t0 < 3.0  # it was 9 s and 3.2 GB for the first alone
    assert info_of(s, "guidance").state["path_id"] == "good"
    # a path sent during a run is ignored; the run keeps its path
    got = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "obs"), lambda smp: got.append(smp))
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, 0.3, 0.95, 0.0)))
    assert wait_for(lambda: got)
    paths.put(encode(Path("fish1", "intruder", [[0.3, 0.5], [2.7, 0.5]])))
    assert wait_for(lambda: info_of(s, "guidance").counters.get("ignored.path", 0) == 1)
    assert info_of(s, "guidance").state["path_id"] == "good"
    sub.undeclare()
    log = (bus.log_dir / "guidance.log").read_text()
    assert "Traceback" not in log and "MemoryError" not in log


def test_non_finite_results_are_not_sent_and_errors_do_not_flood_the_log(bus):
    """A reset at x = 1e308 gives d = -inf: guidance does not send it (refused.obs); a thousand of
    them log a handful of lines."""
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    bus.start("guidance", "koi.services.guidance")
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance"})
    s.put(KEYS.fish("fish1", "path"), encode(Path("fish1", "p", [[0.3, 1.0], [2.7, 1.0]])))
    assert wait_for(lambda: info_of(s, "guidance").state["path_id"] == "p")
    got = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "obs"), lambda smp: got.append(smp))
    pose_pub = declare_publisher(s, KEYS.fish("fish1", "pose"))
    for i in range(1000):
        pose_pub.put(encode(Pose("fish1", i + 1, time.time(), 1e308, -1e308, 0.0, "sim", k=0, run=100 + i)))
    assert wait_for(lambda: info_of(s, "guidance").counters.get("refused.obs", 0) == 1000, 20)
    sub.undeclare()
    assert got == []
    log = (bus.log_dir / "guidance.log").read_text().splitlines()
    assert len(log) < 40, len(log)


def test_a_message_for_another_fish_on_this_fish_key_is_dropped(bus):
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    s = bus.client()
    bus.wait_alive(s, {"sim"})
    poses = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: poses.append(smp))
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("other", 1, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "sim").counters.get("dropped.reset", 0) == 1)
    time.sleep(0.3)
    assert poses == []  # not obeyed
    sub.undeclare()


def _threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("Threads:")).split()[1])


def test_a_flood_of_bad_policy_updates_costs_one_worker(bus):
    child = bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"policy"})
    before = _threads(child.proc.pid)
    pub = declare_publisher(s, KEYS.policy("fish1"))
    blob = os.urandom(1 << 19)
    n = 60
    for i in range(n):
        pub.put(encode(PolicyUpdate("fish1", f"v{i}", "onnx", "00" * 32, blob, time.time(), "flood\nforged line")))
    peak = before
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        peak = max(peak, _threads(child.proc.pid))
        c = info_of(s, "policy").counters
        if c.get("rejected.policy", 0) + c.get("superseded.policy", 0) == n:
            break
        time.sleep(0.05)
    c = info_of(s, "policy").counters
    assert c.get("rejected.policy", 0) + c.get("superseded.policy", 0) == n and c.get("rejected.policy", 0) >= 1
    assert peak <= before + 1  # was one thread per update
    pub.put(encode(PolicyUpdate("fish2", "v", "onnx", "00" * 32, b"x", time.time(), "t")))  # name != key
    assert wait_for(lambda: info_of(s, "policy").counters.get("dropped.policy", 0) == 1)
    log = (bus.log_dir / "policy.log").read_text()
    assert "forged line" not in "\n".join(line for line in log.splitlines() if "flood\\n" not in line)
