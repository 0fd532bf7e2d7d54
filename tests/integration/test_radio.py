"""The radio gateway and the firmware emulator as real processes over a pty link: commands reach
the fish and are acknowledged, the failsafe trips within 0.9-1.1 s and latches, a done obs disarms
without a trip, stale and foreign actions are ignored, signed links reject what they must, the
emulator's own link timeout, and a port that goes away and comes back."""

import time

import pytest

from koi.proto import Action, Keys, Obs, Reset, decode, encode
from koi.services.radio.link import Link
from koi.services.runtime.bus import declare_publisher
from tests.integration.test_services import info_of, wait_for

KEYS = Keys()


@pytest.fixture
def link(tmp_path):
    lk = Link(tmp_path / "tty")
    yield lk
    lk.close()


def start_pair(bus, link, gateway_args=(), fish_args=()):
    gw = bus.start("radio", "koi.services.radio", ["--port", link.paths[0], *gateway_args])
    fw = bus.start("emulator", "koi.services.radio.emulate", ["--port", link.paths[1], *fish_args])
    s = bus.client()
    bus.wait_alive(s, {"radio", "emulator"})
    return gw, fw, s


def collect(s, topic):
    got = []
    sub = s.declare_subscriber(KEYS.fish("fish1", topic), lambda smp: got.append((time.monotonic(), decode(
        topic, smp.payload.to_bytes()))))
    return got, sub


def test_commands_reach_the_fish_and_the_failsafe_trips_and_latches(bus, link):
    gw, fw, s = start_pair(bus, link)
    applied, sub_a = collect(s, "applied")
    telemetry, sub_t = collect(s, "telemetry")
    actions = declare_publisher(s, KEYS.fish("fish1", "action"))
    resets = declare_publisher(s, KEYS.fish("fish1", "reset"))
    time.sleep(0.5)
    assert info_of(s, "radio").state["gateway"] == "disarmed"
    actions.put(encode(Action("fish1", 1, 0, time.time(), 6, 0.35, "t")))  # not armed: ignored
    resets.put(encode(Reset("fish1", 1, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "armed")
    for k in range(4):
        actions.put(encode(Action("fish1", 1, k, time.time(), 6, 0.35, "t")))
        time.sleep(0.1)
    actions.put(encode(Action("fish1", 1, 2, time.time(), 0, -0.26, "t")))  # stale k
    actions.put(encode(Action("fish1", 2, 9, time.time(), 0, -0.26, "t")))  # another run
    t_last = time.monotonic()
    assert wait_for(lambda: any(a.mode == 0 and abs(a.u - 0.35) < 1e-9 for _, a in applied))
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "failsafe", 5)
    assert wait_for(lambda: any(a.mode == 1 and t > t_last for t, a in applied), 2)
    stops = [t for t, a in applied if a.mode == 1 and t > t_last]
    assert stops and 0.85 <= stops[0] - t_last <= 1.2, (t_last, [(t, a.mode, a.u) for t, a in applied])
    c = info_of(s, "radio").counters
    assert c.get("ignored.action") == 3 and c.get("sent.action") == 4 and c.get("acked", 0) >= 4 and c.get("trips") == 1
    state = info_of(s, "radio").state
    assert state["rtt_s"] is not None and state["rtt_s"] < 0.1
    actions.put(encode(Action("fish1", 1, 7, time.time(), 6, 0.35, "t")))  # latched: still ignored
    time.sleep(0.3)
    assert info_of(s, "radio").state["gateway"] == "failsafe"
    assert info_of(s, "emulator").state["state"] == "stopped"
    n = info_of(s, "emulator").counters.get("rx.ok", 0)
    time.sleep(1.0)  # tripped, the gateway repeats its stop every 0.2 s
    assert info_of(s, "emulator").counters.get("rx.ok", 0) - n >= 4
    assert any(t.gateway == "failsafe" and t.trips == 1 for _, t in telemetry)
    assert wait_for(lambda: any(t.link == "ok" and t.battery_v > 7 for _, t in telemetry), 3)
    # a new run re-arms; its done obs disarms without a trip
    resets.put(encode(Reset("fish1", 2, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "armed")
    actions.put(encode(Action("fish1", 2, 0, time.time(), 5, 0.26, "t")))
    time.sleep(0.2)
    s.put(KEYS.fish("fish1", "obs"), encode(Obs("fish1", 2, 1, time.time(), 1, 0.1, 0.0, 0.0, 0.0, 1.0, True,
                                                "end_of_path", "p")))
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "disarmed")
    time.sleep(1.2)
    assert info_of(s, "radio").counters.get("trips") == 1  # no second trip
    assert info_of(s, "emulator").state["state"] == "stopped"
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "koi.services.cli", "radio", "arm", "--run", "3", "--connect", bus.endpoint],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "armed" and info_of(s, "radio").state["armed_run"] == 3)
    sub_a.undeclare()
    sub_t.undeclare()


def test_signed_link_and_mismatched_keys(bus, link, tmp_path):
    key = tmp_path / "radio.key"
    key.write_bytes(bytes(range(32)))
    other = tmp_path / "other.key"
    other.write_bytes(bytes(range(1, 33)))
    gw, fw, s = start_pair(bus, link, ["--key", str(key)], ["--key", str(other)])
    time.sleep(1.0)
    c = info_of(s, "emulator").counters
    assert c.get("bad.tag", 0) >= 3 and c.get("rx.ok", 0) == 0  # the gateway's stop commands, wrongly signed
    bad = tmp_path / "short.key"
    bad.write_bytes(b"x" * 8)
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "koi.services.cli", "radio", "--port", link.paths[0], "--key", str(bad),
                        "--connect", bus.endpoint], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "has 8" in p.stderr and "Traceback" not in p.stderr


def test_emulator_stops_on_its_own_link_timeout_and_the_port_comes_back(bus, link):
    gw, fw, s = start_pair(bus, link)
    actions = declare_publisher(s, KEYS.fish("fish1", "action"))
    resets = declare_publisher(s, KEYS.fish("fish1", "reset"))
    time.sleep(0.3)
    resets.put(encode(Reset("fish1", 1, 1.0, 1.0, 0.0)))
    assert wait_for(lambda: info_of(s, "radio").state["gateway"] == "armed")
    stop = time.monotonic() + 4
    k = 0

    def keep_acting():
        nonlocal k
        actions.put(encode(Action("fish1", 1, k, time.time(), 3, 0.0, "t")))
        k += 1

    while time.monotonic() < stop - 3:
        keep_acting()
        time.sleep(0.1)
    assert info_of(s, "emulator").state["state"] == "swimming"
    link.connected = False  # the radio goes quiet: the fish stops itself after 1 s
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.6:
        keep_acting()
        time.sleep(0.1)
    assert info_of(s, "emulator").state["state"] == "link_lost"
    link.connected = True
    while time.monotonic() - t0 < 2.5:
        keep_acting()
        time.sleep(0.1)
    assert wait_for(lambda: info_of(s, "emulator").state["state"] == "swimming", 3)


def test_a_port_that_goes_away_is_reopened(bus, link):
    gw, fw, s = start_pair(bus, link)
    time.sleep(0.5)
    link.unplug(0)
    log = bus.log_dir / "radio.log"
    assert wait_for(lambda: "serial port lost" in log.read_text(), 5)
    assert wait_for(lambda: info_of(s, "radio").state["port"] == "down", 3)
    time.sleep(0.5)
    link.replug(0)
    assert wait_for(lambda: "serial port back" in log.read_text(), 10)
    # and the link carries frames again: the gateway's stop commands reach the fish
    n = info_of(s, "emulator").counters.get("rx.ok", 0)
    assert wait_for(lambda: info_of(s, "emulator").counters.get("rx.ok", 0) > n + 2, 5)
    assert gw.alive() and fw.alive()


def test_policy_radio_firmware_physics_fish_camera_loop(bus, link):
    """policy -> radio -> serial -> firmware -> physics fish -> camera -> guidance (step clock):
    a short run goes to its end with no hardware, and the recording of it holds the chain."""
    from koi.proto import Path
    from koi.services.up.driver import Driver

    bus.start("sim", "koi.services.sim", ["--engine", "physics", "--radio"])
    bus.start("guidance", "koi.services.guidance", ["--step-clock"])
    bus.start("policy", "koi.services.policy")
    gw, fw, s = start_pair(bus, link)
    bus.wait_alive(s, {"sim", "guidance", "policy"})
    applied, sub = collect(s, "applied")
    poses, sub_p = collect(s, "pose")
    driver = Driver(s, KEYS, "fish1")
    driver.send_path("line", [[0.4, 1.0], [1.6, 1.0]])
    log = driver.run_episode(1, (0.45, 0.97, 0.0), progress_timeout=10.0)
    sub.undeclare()
    sub_p.undeclare()
    assert log.done is not None and log.done.reason == "end_of_path", log.done
    assert sum(1 for _, a in applied if a.mode == 0) >= 3
    assert {p.source for _, p in poses} == {"camera-sim"} and all(p.k is None for _, p in poses)
    xs = [p.x for _, p in poses]
    assert max(xs) > 1.4  # it swam along the line
    c = info_of(s, "sim").counters
    assert c.get("applied.mode0", 0) >= 3 and c.get("rx.action", 0) == 0  # driven by the firmware, not the actions
    driver.close()


def test_a_noisy_link_is_counted_and_a_restarted_gateway_is_resynced(bus, link, tmp_path):
    """Byte loss and bit flips on the link: frames rejected per reason, nothing crashes; a keyed
    gateway that restarts (a new random seq) is taken again after the fish's resync."""
    key = tmp_path / "radio.key"
    key.write_bytes(bytes(range(32)))
    gw, fw, s = start_pair(bus, link, ["--key", str(key)], ["--key", str(key)])
    assert wait_for(lambda: info_of(s, "emulator").counters.get("rx.ok", 0) >= 3, 5)
    link.loss, link.flip = 0.05, 0.05
    time.sleep(2.0)
    link.loss = link.flip = 0.0
    c = info_of(s, "emulator").counters
    assert c.get("rx.bad", 0) >= 2 and sum(v for k, v in c.items() if k.startswith("bad.")) == c["rx.bad"]
    ok = info_of(s, "emulator").counters.get("rx.ok", 0)
    assert wait_for(lambda: info_of(s, "emulator").counters.get("rx.ok", 0) > ok + 3, 5)  # clean again
    gw.proc.kill()
    gw.proc.wait()
    bus.children.remove(gw)
    before = info_of(s, "emulator").counters.get("rx.ok", 0)
    bus.start("radio", "koi.services.radio", ["--port", link.paths[0], "--key", str(key)])
    # its random first seq is either inside the window (taken at once) or not (taken after 2.5 s
    # of nothing accepted: "seq resync" in the fish's log); either way within a few seconds
    assert wait_for(lambda: info_of(s, "emulator").counters.get("rx.ok", 0) > before + 3, 10)
    log = (bus.log_dir / "emulator.log").read_text()
    assert fw.alive() and "Traceback" not in log
