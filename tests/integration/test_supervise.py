"""koi up supervises its children: a service SIGKILLed mid-run is restarted under its stable
instance name and the loop resumes with a new run; a stopped recorder does not stall the loop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time


def pid_of(instance: str, parent: int) -> int | None:
    """The pid of `parent`'s child running with `--instance instance` (not another test's)."""
    out = subprocess.run(["pgrep", "-P", str(parent), "-f", "--", f"--instance {instance}"], capture_output=True,
                         text=True).stdout.split()
    return int(out[0]) if out else None


def start_up(out, *extra, episodes: int = 2):
    return subprocess.Popen([sys.executable, "-m", "koi.services.cli", "up", "--sim", "--realtime", "--episodes", str(episodes),
                             "--curve", "line", "--out", str(out), "--no-plots", "--timeout", "20", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_pid(instance: str, parent: int, timeout: float = 20.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pid = pid_of(instance, parent)
        if pid is not None:
            return pid
        time.sleep(0.1)
    raise AssertionError(f"no process with --instance {instance}")


def wait_log(path, text: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError(f"{path.name} did not say {text!r} within {timeout:.0f} s")


def test_a_killed_policy_is_restarted_and_the_loop_resumes_with_a_new_run(tmp_path):
    up = start_up(tmp_path, episodes=1)
    try:
        pid = wait_pid("up-policy", up.pid)
        wait_log(tmp_path / "logs" / "sim.log", "reset: run 0 at")  # the lab is up and the run has begun
        time.sleep(2.0)  # mid-run: the episode (about 11 s) is under way
        os.kill(pid, signal.SIGKILL)
        out, err = up.communicate(timeout=120)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, err + out
    assert "policy died and was restarted; a new run follows" in out
    sup = json.loads((tmp_path / "supervision.json").read_text())
    kinds = [(e["event"], e["child"]) for e in sup["events"]]
    assert kinds[:3] == [("died", "policy"), ("restarted", "policy"), ("run_ended", "policy")], kinds
    alive = next(e["t"] for e in sup["events"] if e["event"] == "alive")
    resumed = next(e["t"] for e in sup["events"] if e["event"] == "resumed")
    assert 0 <= resumed - alive < 2.0  # the new run's first action within 2 s of the new token
    assert sup["restarts"] == {"policy": 1}
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["services"]["policy"]["instance"] == "up-policy" and run["services"]["policy"]["restarts"] == 1
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert [e["reason"] for e in metrics["episodes"]] == ["end_of_path"]
    assert "--- restarted (1)" in (tmp_path / "logs" / "policy.log").read_text()


def test_a_stopped_recorder_does_not_stall_the_loop_and_counts_what_it_lost(tmp_path):
    """SIGSTOP the recorder for longer than the router's lease (10 s): the episodes go on at the
    real-time pace, the router drops the recorder's messages (and then its session), and the
    recorder, running again, counts the gap as lost.seq."""
    up = start_up(tmp_path, "--record")
    try:
        pid = wait_pid("up-record", up.pid)
        wait_log(tmp_path / "logs" / "sim.log", "reset: run 0 at")  # the lab is up: the stall is in the run
        time.sleep(1.0)
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(12.0)
        os.kill(pid, signal.SIGCONT)
        out, err = up.communicate(timeout=120)
        wall = time.monotonic() - t0
    finally:
        if up.poll() is None:
            os.kill(pid, signal.SIGCONT)
            up.kill()
    assert up.returncode == 0, err + out
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    steps = sum(len(e["steps"]) - 1 for e in metrics["episodes"])
    assert [e["reason"] for e in metrics["episodes"]] == ["end_of_path", "end_of_path"]
    assert wall < steps * 0.5 + 10  # no stall beyond the real-time pace (h = 0.5 s a step) and the start
    log = (tmp_path / "logs" / "record.log").read_text()
    lost = int(log.split("lost.seq=")[1].split(",")[0].split(")")[0])
    assert lost > 0, log[-500:]  # how many depends on what the socket buffers took before the lease ran out
