"""Shared fixtures: real processes and Zenoh sessions on loopback, a free port per test,
multicast scouting off, nothing beyond this machine."""

from __future__ import annotations

import argparse
import os
import sys
import time

import pytest
import zenoh

from koi.services.runtime.flags import zenoh_config
from koi.services.up import procs

if os.environ.get("PYTEST_XDIST_WORKER"):
    # several workers share the cores: one compute thread each (and in the processes they start),
    # or torch's and OpenMP's threads, one pool per core in every worker, spin against each other
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "torch" in sys.modules:  # read when torch is imported: too late for this worker's own pool
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


class Bus:
    """A router on a free loopback port plus helpers to start services and open clients."""

    def __init__(self, tmp_path):
        self.port = procs.free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_dir = tmp_path
        self.children: list[procs.Child] = []
        self.sessions: list[zenoh.Session] = []
        router = self.start("router", "koi.services.router", ["--listen", self.endpoint])
        procs.wait_port(router, self.port, 10.0)

    def start(self, name: str, module: str, args: list[str] | None = None) -> procs.Child:
        flags = [] if module == "koi.services.router" else ["--connect", self.endpoint]
        child = procs.start(name, module, flags + (args or []), self.log_dir)
        self.children.append(child)
        return child

    def client(self) -> zenoh.Session:
        ns = argparse.Namespace(config=None, mode="client", connect=[self.endpoint], listen=None, cfg=[])
        s = zenoh.open(zenoh_config(ns))
        self.sessions.append(s)
        return s

    def wait_alive(self, session, services: set[str], timeout: float = 15.0) -> None:
        from koi.services.runtime.bus import AliveWatch

        def check():
            for c in self.children:
                assert c.alive(), f"{c.name} died:\n{c.log_tail()}"

        watch = AliveWatch(session, "koi/svc/*/*")
        try:
            missing = watch.wait_for(services, timeout, check)
        finally:
            watch.close()
        assert not missing, f"not alive: {missing}"

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        procs.stop_all(self.children)


@pytest.fixture
def bus(tmp_path):
    b = Bus(tmp_path)
    yield b
    b.close()


@pytest.fixture
def koi():
    """Run `koi ...` as a real process; returns the CompletedProcess. Past `timeout` it gets SIGTERM
    (koi up then stops its children, as on Ctrl-C) and 10 s later SIGKILL; the TimeoutExpired
    raised carries what it printed."""
    import subprocess

    def run(*args, timeout=120):
        p = subprocess.Popen([sys.executable, "-m", "koi.services.cli", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.terminate()
            try:
                out, err = p.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                out, err = p.communicate()
            raise subprocess.TimeoutExpired(p.args, timeout, output=out, stderr=err) from None
        return subprocess.CompletedProcess(p.args, p.returncode, out, err)

    return run
