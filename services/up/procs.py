"""Child processes of `koi up`: started with the same Python, logged to files, stopped cleanly,
and never left behind: on Linux each child asks the kernel for SIGTERM when its parent dies
(prctl PR_SET_PDEATHSIG), so even a SIGKILL of `koi up` takes the router and services with it."""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


class UpError(RuntimeError):
    """Something `koi up` cannot go on from; the text says what and where to look."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_in_use(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | None  # None only until _spawn starts it
    log_path: Path
    module: str = ""
    args: list = field(default_factory=list)
    env: dict = field(default_factory=dict)
    restarts: int = 0

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in text[-lines:])


PR_SET_PDEATHSIG = 1


def die_with_parent():
    """A preexec_fn: the child gets SIGTERM when the process that started it dies (Linux); None
    elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    parent = os.getpid()

    def arm() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGTERM)

    return arm


def start(name: str, module: str, args: list[str], log_dir: Path, extra_env: dict[str, str] | None = None) -> Child:
    """Start `python -m module args...` with stdout and stderr to log_dir/name.log; the child dies
    with this process. `extra_env`: variables set on top of this process's environment."""
    child = Child(name, None, log_dir / f"{name}.log", module, list(args), dict(extra_env or {}))
    _spawn(child, "w")
    return child


def restart(child: Child) -> Child:
    """Start a child that died again, with the same command and environment; its log goes on in
    the same file, and it sees KOI_RESTARTS (how many times it was restarted: its info's
    `state.restarts`)."""
    child.restarts += 1
    with open(child.log_path, "a") as log:
        log.write(f"--- restarted ({child.restarts}) after exit status {child.proc.returncode} ---\n")
    _spawn(child, "a", {"KOI_RESTARTS": str(child.restarts)})
    return child


def _spawn(child: Child, mode: str, more_env: dict[str, str] | None = None) -> None:
    log = open(child.log_path, mode)
    env = dict(os.environ, **child.env, **(more_env or {}), PYTHONUNBUFFERED="1")
    child.proc = subprocess.Popen([sys.executable, "-m", child.module, *child.args], stdout=log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env=env, start_new_session=True, preexec_fn=die_with_parent())
    log.close()


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    """Run cmd to its end with its output captured (text), dying with this process like a child:
    koi up's second runs (a koi up of their own) are never left behind either."""
    return subprocess.run(cmd, capture_output=True, text=True, preexec_fn=die_with_parent())


def wait_port(child: Child, port: int, timeout: float) -> None:
    """Wait until something listens on 127.0.0.1:port, or fail if the child dies or time runs out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not child.alive():
            raise UpError(f"{child.name} exited with status {child.proc.returncode}:\n{child.log_tail()}")
        if port_in_use(port):
            return
        time.sleep(0.05)
    raise UpError(f"{child.name} did not listen on port {port} within {timeout:.0f} s:\n{child.log_tail()}")


def stop_all(children: list[Child], timeout: float = 5.0) -> None:
    """SIGTERM every child, then SIGKILL those still running after `timeout` seconds. A recorder
    (named "record") is stopped and waited for first, so it sees the others' last messages."""
    first = [c for c in children if c.name == "record"]
    rest = [c for c in children if c.name != "record"]
    for group in (first, rest):
        _stop(group, timeout)


def _stop(children: list[Child], timeout: float) -> None:
    for c in children:
        if c.alive():
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for c in children:
        try:
            c.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
