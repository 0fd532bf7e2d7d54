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


def test_a_camera_pose_is_paired_with_its_obs_by_its_seq_whichever_was_filed_first():
    """With a camera's poses (no k) the step's pose is the one the obs names (`pose_seq`), also
    when it was received after the obs (each subscriber's callbacks run on their own thread); an
    obs without pose_seq (an older guidance) takes the last pose received before it; a pose not
    yet filed is None (the run is not complete yet)."""
    from koi.services.up.driver import RunLog, step_pose

    def cam(seq, x):
        return Pose("fish1", seq, 100.0 + seq, x, 0.0, 0.0, "tracker")

    log = RunLog()
    log.frames = [(10.00, cam(6, 0.6)), (10.05, cam(8, 0.8)), (10.04, cam(7, 0.7))]
    for k, pose_seq, t in ((0, 7, 10.03), (1, None, 10.045), (2, 9, 10.06)):
        log.obs[k] = Obs("fish1", 0, k, t, k % 2, 0.1, 0.0, 0.0, 0.0, 0.9, False, None, "p1", pose_seq=pose_seq)
        log.received["obs"][k] = t
    assert step_pose(log, 0).x == 0.7  # received 10 ms after its obs
    assert step_pose(log, 1).x == 0.7  # no pose_seq: the last received before the obs
    assert step_pose(log, 2) is None
    log.frames.append((10.07, cam(9, 0.9)))
    assert step_pose(log, 2).x == 0.9
