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


def _settled_threads(pid: int) -> int:
    """The process's thread count once it has not changed for 0.5 s (a loaded machine starts a
    service's runtime threads late; at most 5 s)."""
    n, since, deadline = _threads(pid), time.monotonic(), time.monotonic() + 5
    while time.monotonic() < deadline and time.monotonic() - since < 0.5:
        time.sleep(0.05)
        m = _threads(pid)
        if m != n:
            n, since = m, time.monotonic()
    return n


def test_a_flood_of_bad_policy_updates_costs_one_worker(bus):
    child = bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"policy"})
    pub = declare_publisher(s, KEYS.policy("fish1"))
    blob = os.urandom(1 << 19)
    # One bad update first, so that threads started once (the update worker, Zenoh's own for large
    # messages) are in `before`; the flood must then add none of its own.
    pub.put(encode(PolicyUpdate("fish1", "warm", "onnx", "00" * 32, blob, time.time(), "warm-up")))
    assert wait_for(lambda: info_of(s, "policy").counters.get("rejected.policy", 0) == 1)
    before = _threads(child.proc.pid)
    n = 60
    for i in range(n):
        pub.put(encode(PolicyUpdate("fish1", f"v{i}", "onnx", "00" * 32, blob, time.time(), "flood\nforged line")))
    peak = before
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        peak = max(peak, _threads(child.proc.pid))
        c = info_of(s, "policy").counters
        if c.get("rejected.policy", 0) + c.get("superseded.policy", 0) == n + 1:
            break
        time.sleep(0.05)
    c = info_of(s, "policy").counters
    assert c.get("rejected.policy", 0) + c.get("superseded.policy", 0) == n + 1 and c.get("rejected.policy", 0) >= 2
    assert peak <= before + 1  # was one thread per update
    pub.put(encode(PolicyUpdate("fish2", "v", "onnx", "00" * 32, b"x", time.time(), "t")))  # name != key
    assert wait_for(lambda: info_of(s, "policy").counters.get("dropped.policy", 0) == 1)
    log = (bus.log_dir / "policy.log").read_text()
    assert "forged line" not in "\n".join(line for line in log.splitlines() if "flood\\n" not in line)


def test_realtime_failsafe_stops_the_fish_and_latches(bus):
    """No action for --failsafe-s: the fish stops (the surrogate stays put), frames keep coming
    without k, info says why; a reset swims again; a done obs stops it as end_of_run."""
    from koi.proto import Obs

    bus.start("sim", "koi.services.sim", ["--failsafe-s", "0.6"])
    s = bus.client()
    bus.wait_alive(s, {"sim"})
    poses = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "pose"), lambda smp: poses.append((time.monotonic(), smp)))
    t0 = time.monotonic()
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 5, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "sim").state.get("stopped") == "failsafe", 5)
    t_stop = time.monotonic() - t0
    assert 0.55 < t_stop < 1.5, t_stop
    time.sleep(1.0)  # 0.8 s of frames after the stop: 20 at 25 Hz
    from koi.proto import decode

    late = [decode("pose", smp.payload.to_bytes()) for t, smp in poses if t - t0 > t_stop + 0.2]
    assert len(late) >= 10 and all(p.k is None for p in late)  # still seen by the camera, no more steps
    assert len({(p.x, p.y) for p in late}) == 1  # the surrogate fish stays put
    assert "fish stopped (failsafe)" in (bus.log_dir / "sim.log").read_text()
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 6, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "sim").state.get("stopped") is None, 5)
    s.put(KEYS.fish("fish1", "obs"), encode(Obs("fish1", 6, 1, time.time(), 0, 0.1, 0.0, 0.0, 0.0, 1.0, True,
                                                "end_of_path", "p")))
    assert wait_for(lambda: info_of(s, "sim").state.get("stopped") == "end_of_run", 5)
    sub.undeclare()


def lockstep_lab(bus, curve: str, seed: int):
    """A lockstep sim, guidance and LOS policy up, guidance holding path "p" (episode 0 of `curve`
    under `seed`); (client session, the episode's start, the obs heard so far, their subscriber)."""
    from koi.proto import decode
    from koi.services.guidance.curves import episode_curve

    bus.start("sim", "koi.services.sim", ["--lockstep"])
    bus.start("guidance", "koi.services.guidance")
    bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance", "policy"})
    P, start = episode_curve(curve, seed, 0)
    s.put(KEYS.fish("fish1", "path"), encode(Path("fish1", "p", P.tolist())))
    assert wait_for(lambda: info_of(s, "guidance").state["path_id"] == "p")
    obs = []
    sub = s.declare_subscriber(KEYS.fish("fish1", "obs"), lambda smp: obs.append(decode("obs", smp.payload.to_bytes())))
    return s, start, obs, sub


def test_lockstep_survives_a_policy_restart_mid_run(bus):
    """SIGKILL the policy mid-run in lockstep: guidance sends the waiting obs again and the sim its
    pose, and the restarted policy finishes the run."""
    import signal

    s, start, obs, sub = lockstep_lab(bus, "bezier6", 3)
    policy = next(c for c in bus.children if c.name == "policy")
    policy.proc.send_signal(signal.SIGSTOP)  # frozen: the run waits at step 0
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, *start)))
    time.sleep(1.3)
    policy.proc.kill()
    policy.proc.wait()
    bus.children.remove(policy)
    bus.start("policy", "koi.services.policy")
    assert wait_for(lambda: any(o.done for o in obs), 30)
    sub.undeclare()
    c = info_of(s, "guidance").counters
    assert c.get("resent.obs", 0) >= 2
    ks = sorted({o.k for o in obs})
    assert ks == list(range(len(ks))) and len(ks) > 10
    log = (bus.log_dir / "guidance.log").read_text()
    assert log.count("no action for obs") == 1  # the stall is logged once


def test_a_lockstep_sim_hears_no_obs_and_asks_guidance_before_sending_a_pose_again(bus):
    """After a run's done obs no action comes: the lockstep sim, which does not subscribe to obs,
    asks guidance, learns the run has ended and sends nothing more; a stall with nobody to ask
    (the sim alone) still sends the step's pose again."""
    s, start, obs, sub = lockstep_lab(bus, "paper", 1)
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 1, *start)))
    assert wait_for(lambda: any(o.done for o in obs), 30)
    time.sleep(1.5)  # three stall periods of the sim's watch
    sub.undeclare()
    g = info_of(s, "guidance")
    assert g.state["run"] == 1 and g.state["done"] is True
    sim = info_of(s, "sim")
    assert sim.counters.get("rx.obs", 0) == 0
    assert sim.counters.get("resent.pose", 0) == 0
    assert sum(o.done for o in obs) == 1  # guidance was not asked for its done obs again
    assert "no action for step" not in (bus.log_dir / "sim.log").read_text()

    for name in ("guidance", "policy"):  # nobody left to ask, nobody to act: the stall resends
        child = next(c for c in bus.children if c.name == name)
        child.proc.kill()
        child.proc.wait()
        bus.children.remove(child)
    s.put(KEYS.fish("fish1", "reset"), encode(Reset("fish1", 2, *start)))
    assert wait_for(lambda: info_of(s, "sim").counters.get("resent.pose", 0) >= 2, 10)


def test_a_restarted_guidance_rejoins_the_run_through_the_task_queryable(bus):
    """SIGKILL guidance mid-run (lockstep): the new one asks koi up's driver for the task, takes the
    path and the run, and the run finishes."""
    import threading

    from koi.services.guidance.curves import episode_curve
    from koi.services.up.driver import Driver

    bus.start("sim", "koi.services.sim", ["--lockstep"])
    guidance = bus.start("guidance", "koi.services.guidance")
    policy = bus.start("policy", "koi.services.policy")
    s = bus.client()
    bus.wait_alive(s, {"sim", "guidance", "policy"})
    driver = Driver(s, KEYS, "fish1")
    P, start = episode_curve("bezier6", 4, 0)
    driver.send_path("p4", P)
    import signal

    policy.proc.send_signal(signal.SIGSTOP)  # hold the run at step 0 while guidance is replaced
    result = {}
    runner = threading.Thread(target=lambda: result.update(log=driver.run_episode(1, start, 20.0)), daemon=True)
    runner.start()
    time.sleep(0.5)
    guidance.proc.kill()
    guidance.proc.wait()
    bus.children.remove(guidance)
    bus.start("guidance", "koi.services.guidance")
    bus.wait_alive(s, {"guidance"})
    time.sleep(0.3)
    policy.proc.send_signal(signal.SIGCONT)
    runner.join(40)
    assert "log" in result and result["log"].done is not None, "the run did not finish"
    infos = info_of(s, "guidance")
    assert infos.counters.get("rejoined.task") == 1 and infos.state["path_id"] == "p4"
    assert "rejoined: path p4, run 1" in (bus.log_dir / "guidance.log").read_text()
    driver.close()


def test_losing_and_regaining_the_router_is_logged_once_each(bus):
    bus.start("guidance", "koi.services.guidance")
    s = bus.client()
    bus.wait_alive(s, {"guidance"})
    router = next(c for c in bus.children if c.name == "router")
    router.proc.kill()
    router.proc.wait()
    bus.children.remove(router)
    log = bus.log_dir / "guidance.log"
    assert wait_for(lambda: "lost the router" in log.read_text(), 10)
    time.sleep(1.0)
    bus.start("router2", "koi.services.router", ["--listen", bus.endpoint])
    assert wait_for(lambda: "router is back" in log.read_text(), 20), log.read_text()
    text = log.read_text()
    assert text.count("lost the router") == 1 and text.count("router is back") == 1
