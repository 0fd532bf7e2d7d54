"""The driver against a scripted fish on a real router: every message of a run is filed, a done
obs wakes it (it does not wait for its poll), a stale done of another run does not end one, and
bad payloads are counted and lose nothing."""

from __future__ import annotations

import threading
import time

import msgpack

from koi.proto import Action, Keys, Obs, Pose, decode, encode
from koi.proto.codec import SCHEMA_VERSION
from koi.services.runtime.bus import declare_publisher, wait_matched
from koi.services.up import driver as driver_mod
from koi.services.up.driver import Driver, complete, steps_of

KEYS = Keys()
K = 30  # steps of the scripted run


class ScriptedFish:
    """On each reset, publishes a whole run at once: poses and obs 0..K (the last one done) and
    actions 0..K-1; first, if asked, a done obs of an older run."""

    def __init__(self, session, stale_done: bool = False, garbage: bool = False):
        self.pub = {t: declare_publisher(session, KEYS.fish("fish1", t)) for t in ("pose", "obs", "action")}
        self.stale_done, self.garbage = stale_done, garbage
        self.sub = session.declare_subscriber(KEYS.fish("fish1", "reset"), self._on_reset)

    def _obs(self, run: int, k: int, done: bool) -> Obs:
        return Obs("fish1", run, k, time.time(), 0, 0.1, 0.01 * k, 0.0, 0.0, 0.9, done,
                   "end_of_path" if done else None, "p1")

    def _on_reset(self, sample) -> None:
        r = decode("reset", sample.payload.to_bytes())
        if self.stale_done:
            self.pub["obs"].put(encode(self._obs(r.run - 1, 5, True)))
        if self.garbage:  # not msgpack on each topic, and an action without its fields
            for t in ("pose", "obs", "action"):
                self.pub[t].put(b"\xc1")
            self.pub["action"].put(msgpack.packb({"schema": SCHEMA_VERSION, "fish": "fish1", "run": r.run}))
        for k in range(K + 1):
            self.pub["pose"].put(encode(Pose("fish1", k, time.time(), 0.01 * k, 0.0, 0.0, "sim", k=k, run=r.run)))
            self.pub["obs"].put(encode(self._obs(r.run, k, k == K)))
            if k < K:
                self.pub["action"].put(encode(Action("fish1", r.run, k, time.time(), 3, 0.0, "los")))


def _run(bus, monkeypatch, stale_done: bool, garbage: bool = False):
    monkeypatch.setattr(driver_mod, "POLL_S", 60.0)  # only a done obs can end the wait in time
    fish = ScriptedFish(bus.client(), stale_done, garbage)
    drv = Driver(bus.client(), KEYS, "fish1")
    assert wait_matched(list(fish.pub.values()) + [drv._pub["reset"]], 10.0)
    calls = []
    result = {}
    runner = threading.Thread(target=lambda: result.update(log=drv.run_episode(2, (0.0, 0.0, 0.0), 20.0,
                                                                               lambda: calls.append(1))),
                              daemon=True)
    runner.start()
    runner.join(30)
    drv.close()
    return result.get("log"), calls, drv


def test_a_run_is_filed_whole_and_its_done_obs_wakes_the_driver(bus, monkeypatch):
    log, calls, drv = _run(bus, monkeypatch, stale_done=False)
    assert log is not None, "run_episode did not return within 30 s: the done obs did not wake the driver"
    assert log.done.k == K and complete(log)
    steps = steps_of(log)
    assert [s["k"] for s in steps] == list(range(K + 1))
    assert steps[7]["x"] == 0.07 and steps[-1]["m"] is None
    assert calls, "check() was never called"
    assert drv.dropped == 0


def test_a_done_obs_of_another_run_does_not_end_this_one(bus, monkeypatch):
    log, _, drv = _run(bus, monkeypatch, stale_done=True)
    assert log is not None and log.done.run == 2 and log.done.k == K and complete(log)
    assert drv.runs[1].done.k == 5  # filed under its own run


def test_bad_payloads_are_counted_and_the_run_is_still_filed_whole(bus, monkeypatch):
    """A pose, obs or action that does not decode is counted in `dropped` and loses nothing of the run."""
    log, _, drv = _run(bus, monkeypatch, stale_done=False, garbage=True)
    assert log is not None and log.done.k == K and complete(log)
    assert drv.dropped == 4
