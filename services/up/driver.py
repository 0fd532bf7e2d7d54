"""A bus client that drives episodes: publishes path and reset, collects pose, obs and action.

It is what `koi up` and the loop benchmark use, and what anyone replacing a service can copy:
publish `path`, wait until guidance reports the path's id in its info state, publish `reset`,
then read `obs` until one is `done`. It answers the queryable `<prefix>/<fish>/task` with the task
in force (path, run, reset stamp, last step seen), so a guidance that restarts rejoins the run.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field

import zenoh

from koi.proto import DecodeError, Keys, Path, Reset, Task, decode, encode
from koi.services.runtime.bus import MSGPACK, declare_publisher
from koi.services.runtime.node import fish_infos
from koi.services.up.procs import UpError


POLL_S = 0.2
"""s: how often a run's messages are filed, progress and check() looked at, while no done obs comes."""
REST_POLL_S = 0.002
"""s: how often the rest of a finished run (messages that arrive after its done obs) is looked for."""


@dataclass
class RunLog:
    """Messages of one run by step index, with their receive times (time.time())."""

    poses: dict = field(default_factory=dict)
    obs: dict = field(default_factory=dict)
    actions: dict = field(default_factory=dict)
    received: dict = field(default_factory=lambda: defaultdict(dict))  # topic -> k -> recv time
    done: object = None
    frames: list = field(default_factory=list)  # (recv time, pose) of poses without k (a camera's)


class Driver:
    def __init__(self, session: zenoh.Session, keys: Keys, fish: str):
        self.session, self.keys, self.fish = session, keys, fish
        self.runs: dict[int, RunLog] = defaultdict(RunLog)
        self.current_run: int | None = None
        # Zenoh's threads append (topic, msg, receive time) and wake the main thread only for a
        # done obs; the main thread files them (`_file`) when woken or every POLL_S. A wake per
        # message cost the driver about as much CPU as a service's work (2-core VM), which the
        # services' own steps then lacked. Only an obs is decoded on Zenoh's thread (its `done`
        # ends the run); a pose or an action is left as its bytes and decoded when filed (at the
        # done obs, or every POLL_S), not beside the services' work in the middle of a step (the
        # lockstep loop 1.012 x as fast, 10 of 10 blocks faster, 2-core VM).
        self._inbox: deque = deque()
        self._done_came = threading.Event()
        self.dropped = 0
        self._subs = [session.declare_subscriber(keys.fish(fish, t), self._on(t)) for t in ("pose", "obs", "action")]
        self._pub = {t: declare_publisher(session, keys.fish(fish, t)) for t in ("path", "reset")}
        self.task: Task | None = None  # what the task queryable answers
        self._task_key = keys.fish(fish, "task")
        self._task_q = session.declare_queryable(self._task_key, self._on_task_query)
        self.seq = {t: 0 for t in self._pub}  # seq is per publisher and key (proto/README.md)

    def _on_task_query(self, query: zenoh.Query) -> None:
        task = self.task
        if task is None:
            return
        try:
            query.reply(self._task_key, encode(Task(task.fish, task.path_id, task.control_points, task.run,
                                                    task.reset_stamp, task.k, time.time())), encoding=MSGPACK)
        except Exception:
            pass  # the querier went away

    def _on(self, topic: str):
        if topic != "obs":
            def cb(sample: zenoh.Sample) -> None:
                self._inbox.append((topic, sample.payload.to_bytes(), time.time()))  # decoded when filed

            return cb

        def cb_obs(sample: zenoh.Sample) -> None:
            t = time.time()
            try:
                msg = decode(topic, sample.payload.to_bytes())
            except DecodeError:
                self.dropped += 1
                return
            self._inbox.append((topic, msg, t))
            if msg.done:
                self._done_came.set()

        return cb_obs

    def _file(self) -> bool:
        """Move the messages that arrived into the run logs (decoding those that came as bytes; a
        bad one is counted in `dropped`); whether there were any."""
        inbox, filed = self._inbox, False
        while inbox:
            topic, msg, t = inbox.popleft()
            if type(msg) is bytes:
                try:
                    msg = decode(topic, msg)
                except DecodeError:
                    self.dropped += 1
                    continue
            self._store(topic, msg, t)
            filed = True
        return filed

    def _store(self, topic: str, msg, t: float) -> None:
        if topic == "pose" and (msg.k is None or msg.run is None):
            # a camera's pose (no k, maybe no run): kept for the run in progress, for step clocks
            run = msg.run if msg.run is not None else self.current_run
            if run is not None:
                self.runs[run].frames.append((t, msg))
            return
        log = self.runs[msg.run]
        getattr(log, {"pose": "poses", "obs": "obs", "action": "actions"}[topic])[msg.k] = msg
        log.received[topic][msg.k] = t
        if topic == "obs" and msg.done:
            log.done = msg
        task = self.task
        if topic == "obs" and task is not None and msg.run == task.run:
            self.task = Task(task.fish, task.path_id, task.control_points, None if msg.done else task.run,
                             None if msg.done else task.reset_stamp, None if msg.done else msg.k)

    def guidance_path_id(self, timeout: float = 1.0) -> set:
        """The path ids the guidance instances for this fish report."""
        return {i.state.get("path_id") for i in fish_infos(self.session, self.keys, "guidance", self.fish, timeout)}

    def send_path(self, path_id: str, control_points, timeout: float = 10.0) -> None:
        """Publish the path and wait until guidance holds it."""
        self.seq["path"] += 1
        pts = [[float(x), float(y)] for x, y in control_points]
        self.task = Task(self.fish, path_id, pts)
        self._pub["path"].put(encode(Path(self.fish, path_id, pts, seq=self.seq["path"])))
        deadline = time.monotonic() + timeout
        while path_id not in self.guidance_path_id():
            if time.monotonic() > deadline:
                raise UpError(f"guidance did not take path {path_id} within {timeout:.0f} s")
            time.sleep(0.002)

    def run_episode(self, run: int, start, progress_timeout: float, check=lambda: None) -> RunLog:
        """Reset the fish to `start` = (x, y, yaw) as run `run` and collect until the run is done.

        Fails if no message arrives for progress_timeout seconds; check() is called regularly
        (to raise if a service died)."""
        self.seq["reset"] += 1
        if self.task is not None:
            self.task = Task(self.fish, self.task.path_id, self.task.control_points, run, time.time(), None)
        self._pub["reset"].put(encode(Reset(self.fish, run, float(start[0]), float(start[1]), float(start[2]),
                                            seq=self.seq["reset"])))
        last = time.monotonic()
        log = self.runs[run]
        self.current_run = run
        while True:
            if self._file():
                last = time.monotonic()
            if log.done is not None:
                break
            if time.monotonic() - last > progress_timeout:
                k = max(log.poses) if log.poses else None
                raise UpError(f"no progress in run {run} for {progress_timeout:.0f} s (last pose k={k})")
            check()
            # a done obs wakes this thread; cleared before filing, so one that comes meanwhile is
            # filed now or wakes the next wait
            self._done_came.wait(POLL_S)
            self._done_came.clear()
        # messages from different publishers can arrive out of order: wait for the rest of the run
        # (the action for the last observation never comes: a done obs ends the run)
        deadline = time.monotonic() + 2.0
        while not complete(log) and time.monotonic() < deadline:
            time.sleep(REST_POLL_S)
            self._file()
        return log

    def close(self) -> None:
        self._task_q.undeclare()
        for s in self._subs:
            s.undeclare()
        for p in self._pub.values():
            p.undeclare()


def step_pose(log: RunLog, k: int):
    """The pose that starts step k: the one carrying k, or (poses from a camera, guidance on its
    step clock) the camera pose observation k names (`pose_seq`; the last so numbered received
    before it, should two sources number alike), else the last camera pose received before it.
    None while that pose has not been filed: each subscriber's callbacks run on their own
    thread, so a pose can be filed after the observation made from it."""
    if k in log.poses:
        return log.poses[k]
    t_obs = log.received["obs"].get(k)
    if t_obs is None:
        return None
    seq = log.obs[k].pose_seq
    frames = log.frames if seq is None else [(t, p) for t, p in log.frames if p.seq == seq]
    before = [p for t, p in frames if t <= t_obs]
    if before:
        return before[-1]
    return frames[0][1] if seq is not None and frames else None


def complete(log: RunLog) -> bool:
    """Whether a finished run has every pose and obs 0..K and every action 0..K-1."""
    K = log.done.k
    return (all(step_pose(log, k) is not None and k in log.obs for k in range(K + 1))
            and all(k in log.actions for k in range(K)))


def steps_of(log: RunLog) -> list[dict]:
    """metrics.json steps (one per pose 0..K) from a run's messages."""
    K = log.done.k
    steps = []
    for k in range(K + 1):
        p = step_pose(log, k)
        if p is None or k not in log.obs:
            raise UpError(f"run {log.done.run}: pose or obs {k} missing")
        o, a = log.obs[k], log.actions.get(k)
        if a is None and k < K:
            raise UpError(f"run {log.done.run}: action {k} missing")
        steps.append({"k": k, "x": p.x, "y": p.y, "yaw": p.yaw, "v": o.v, "d": o.d, "alpha": o.alpha,
                      "beta": o.beta, "reward": o.reward, "m": a.m if k < K else None, "u": a.u if k < K else None})
    return steps
