"""`koi policy`: observation in, action out; learned policies swapped live.

Subscribes `<prefix>/<fish>/obs`, publishes `<prefix>/<fish>/action` for every observation that
is not `done`, with the same `run` and `k` and the deciding policy's name and version in
`policy`. The policy's per-run state is reset at k = 0. A learned policy trained with `see_end`
is handed each obs's `s_left` (the arc length to the path's end) before it decides; an obs
without it leaves the policy's input at its default (an end too far ahead to matter).

Hot swap: the service also subscribes `<prefix>/policy/<name>` (`--name`, default the fish's
name). An update is checked off the event loop by one worker thread (sha256 of the blob, it loads,
a test forward pass gives finite [3, 7] logits); then the switch is queued on the loop, so it
happens between two observations and no step is missed. Updates wait in a queue of one, newest
wins: an update replaced before its check began is counted `superseded.policy`, so a flood of
updates costs one thread and one pending blob. A bad update is rejected with a logged reason
(counted as `rejected.policy`) and the old policy keeps running.

`--policy mpc` serves the look-ahead reference (`mpc.py`), which decides on the pose and the path
rather than on the observation alone: the service then also subscribes `<prefix>/<fish>/pose` (the
poses that start steps, the last few kept by run and step; for a source that does not number
steps, such as the tracker with guidance on its step clock, the latest pose if under 0.2 s old) and `<prefix>/<fish>/path` (checked by
guidance's bus-path rule; a path refused is counted `dropped.path`), and asks the task setter's
queryable for the path if an obs names one it has not seen. A step whose pose or path has not
arrived within 50 ms of its obs is decided by LOS and counted (`nopose.obs`, `nopath.obs`); its action says `los/1`.

`koi policy push PATH` sends a policy file (see services/policy/push.py).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import threading
import time

from koi.proto import Action
from koi.services.guidance import buspath
from koi.services.policy.base import hand_s_left
from koi.services.policy.learned import PolicyLoadError, load_policy_bytes, load_policy_file
from koi.services.policy.los import LOSGains, LOSPolicy
from koi.services.policy.mpc import MPCConfig, MPCPolicy
from koi.services.runtime import Node, add_zenoh_flags
from koi.services.sim.surrogate import ModelError, SurrogateModel
from koi.services.helpfmt import HelpFormatter

POLICIES = ("los", "mpc")
POSES_KEPT = 8
"""Step poses the service keeps for a policy that needs the pose (the MPC): the last few steps'."""
POSE_WAIT_S = 0.05
"""How long an obs waits for its pose before LOS decides the step instead, s."""
LATEST_FRESH_S = 0.2
"""A pose without a step number younger than this stands for the obs's pose, s (a tracker's poses
come every 40 ms)."""
PATHS_KEPT = 4
"""Paths (by id) it keeps for such a policy."""


class PolicyService:
    def __init__(self, node: Node, policy, model: SurrogateModel, name: str):
        self.node, self.policy, self.model = node, policy, model
        self.run: int | None = None
        self.seq = 0
        self.last: tuple[int, int] | None = None
        self.last_action: Action | None = None
        self.last_obs: tuple | None = None  # s_k of the obs last answered (a swapped-in policy's s_{k-1})
        self._pending = None  # the newest update not yet checked (a queue of one)
        self._pending_lock = threading.Lock()
        self._wake = threading.Event()
        self._worker = threading.Thread(target=self._check_loop, daemon=True, name="policy-check")
        self._worker.start()
        self.poses: dict[tuple[int, int], tuple[float, float, float]] = {}  # (run, k) -> x, y, yaw
        self.paths: dict[str, list] = {}  # path id -> control points
        self.path_id: str | None = None  # the path the policy was given
        self.fallback = LOSPolicy(model=model)  # decides a step whose pose or path has not arrived
        node.subscribe("obs", self.on_obs)
        node.subscribe("policy", self.on_update, key=node.keys.policy(name))
        self.waiting = None  # (obs, deadline): an obs whose pose has not arrived yet
        self.latest = None  # (monotonic time, x, y, yaw) of the last pose without a step number
        self.numbered_run = None  # the run of the last pose with a step number
        if getattr(policy, "needs_pose", False):
            node.subscribe("pose", self.on_pose)
            node.subscribe("path", self.on_path)
            node.every(POSE_WAIT_S / 4, self._wait_for_pose)

    # --- the pose and path a look-ahead policy needs ----------------------------------------------
    def on_pose(self, msg, _key) -> None:
        if msg.k is None or msg.run is None:
            # a pose between steps, or from a source that does not number steps (a tracker, with
            # guidance on its step clock taking the latest pose): kept as the latest
            self.latest = (time.monotonic(), msg.x, msg.y, msg.yaw)
            return
        self.numbered_run = msg.run
        self.poses[(msg.run, msg.k)] = (msg.x, msg.y, msg.yaw)
        while len(self.poses) > POSES_KEPT:
            del self.poses[next(iter(self.poses))]
        if self.waiting is not None and (self.waiting[0].run, self.waiting[0].k) == (msg.run, msg.k):
            obs, self.waiting = self.waiting[0], None
            self.answer(obs)

    def on_path(self, msg, _key) -> None:
        try:
            self.paths[msg.id] = buspath.check(msg.control_points).tolist()
        except buspath.BusPathError as exc:
            self.node.count_and_log("dropped.path", "refused path %s: %s", msg.id, exc)
            return
        while len(self.paths) > PATHS_KEPT:
            del self.paths[next(iter(self.paths))]

    def ask_task(self) -> None:
        """Ask the task setter for the path in force (a service started after the path was sent)."""
        self.node.ask_task(self._task_path)

    def _task_path(self, task) -> None:
        try:
            self.paths[task.path_id] = buspath.check(task.control_points).tolist()
        except buspath.BusPathError as exc:
            self.node.count_and_log("dropped.task", "task's path %s refused: %s", task.path_id, exc)

    def _decide(self, msg) -> tuple[int, str]:
        """The action for obs `msg`: the policy's, given the pose and path when it needs them; LOS
        for a step whose pose or path has not arrived (counted `nopose.obs`, `nopath.obs`)."""
        p, fb = self.policy, self.fallback
        obs = (msg.t_a, msg.v, msg.d, msg.alpha, msg.beta)
        hand_s_left(p, msg.s_left)  # nil (an obs from a guidance that does not send it): the input's default
        if not getattr(p, "needs_pose", False):
            return p.act(*obs), p.name
        if msg.path_id != self.path_id:
            cp = self.paths.get(msg.path_id)
            if cp is None:
                self.node.count_and_log("nopath.obs", "no path %s for obs %s/%s yet: LOS decides", msg.path_id,
                                        msg.run, msg.k)
                self.ask_task()
                return fb.act(*obs), fb.name
            p.set_path(cp)
            self.path_id = msg.path_id
        pose = self._pose_of(msg)
        if pose is None:
            self.node.count_and_log("nopose.obs", "no pose for obs %s/%s: LOS decides this step", msg.run, msg.k)
            return fb.act(*obs), fb.name
        p.see_pose(msg.k, *pose)
        fb.act(*obs)  # LOS keeps its integral state current, in case it has to stand in
        return p.act(*obs), p.name

    def _pose_of(self, msg):
        """The pose obs `msg` was computed from: the numbered pose of its run and step, or, where
        the run's poses carry no step numbers, the latest pose if it is fresh (< LATEST_FRESH_S)."""
        pose = self.poses.get((msg.run, msg.k))
        if pose is None and self.numbered_run != msg.run and self.latest is not None \
                and time.monotonic() - self.latest[0] < LATEST_FRESH_S:
            pose = self.latest[1:]
        return pose

    def state(self) -> dict:
        return {"policy": self.policy.name, "run": self.last[0] if self.last else None,
                "k": self.last[1] if self.last else None}

    def on_obs(self, msg, _key) -> None:
        if msg.done:
            return
        if (getattr(self.policy, "needs_pose", False) and (msg.run, msg.k) != self.last
                and self._pose_of(msg) is None):
            # the obs overtook its pose on the bus (they come from different publishers): wait for it
            self.waiting = (msg, time.monotonic() + POSE_WAIT_S)
            return
        self.waiting = None
        self.answer(msg)

    def _wait_for_pose(self, _t: float) -> None:
        if self.waiting is not None and time.monotonic() >= self.waiting[1]:
            msg, self.waiting = self.waiting[0], None
            self.answer(msg)

    def answer(self, msg) -> None:
        """Decide and publish the action of obs `msg`."""
        if (msg.run, msg.k) == self.last and self.last_action is not None:
            # an obs sent again (guidance saw no action for it): the same answer, the policy's state untouched
            self.node.counters["repeated.obs"] += 1
            self.node.publish("action", self.last_action)
            return
        if msg.run != self.run or msg.k == 0:
            self.policy.reset()
            self.fallback.reset()
            self.run = msg.run
        m, by = self._decide(msg)
        self.last, self.last_obs = (msg.run, msg.k), (msg.t_a, msg.v, msg.d, msg.alpha, msg.beta)
        self.seq += 1
        self.last_action = Action(self.node.fish, msg.run, msg.k, time.time(), m, float(self.model.X[m]), by,
                                  seq=self.seq)
        self.node.publish("action", self.last_action)

    # --- hot swap -------------------------------------------------------------------------------
    def on_update(self, msg, _key) -> None:
        with self._pending_lock:
            if self._pending is not None:
                self.node.counters["superseded.policy"] += 1
            self._pending = msg
        self._wake.set()

    def _check_loop(self) -> None:
        while True:
            self._wake.wait()
            with self._pending_lock:
                msg, self._pending = self._pending, None
                self._wake.clear()
            if msg is not None:
                self._check_update(msg)

    def _check_update(self, msg) -> None:
        try:
            digest = hashlib.sha256(msg.blob).hexdigest()
            if digest != msg.sha256:
                raise PolicyLoadError(f"sha256 mismatch: blob has {digest[:12]}..., update says {msg.sha256[:12]}...")
            policy = load_policy_bytes(msg.blob, msg.format)
        except PolicyLoadError as exc:
            self.node.call_soon(self._reject, msg, str(exc))
            return
        except Exception as exc:  # anything else a hostile blob provokes
            self.node.call_soon(self._reject, msg, f"{type(exc).__name__}: {str(exc)[:200]}")
            return
        self.node.call_soon(self._switch, policy, msg)

    def _reject(self, msg, reason: str) -> None:
        self.node.counters["rejected.policy"] += 1
        self.node.log.warning("rejected policy update %s from %s: %s; keeping %s", msg.version, msg.source or "?",
                              reason, self.policy.name)

    def _switch(self, policy, msg) -> None:
        old = self.policy.name
        if self.last_action is not None and hasattr(policy, "see_action"):
            policy.see_action(self.last_action.m)  # mid-run: the fish swims the action sent last
        if self.last_obs is not None and hasattr(policy, "see_obs"):
            policy.see_obs(*self.last_obs)  # and its next change is from the obs answered last
        self.policy = policy
        self.node.counters["swapped.policy"] += 1
        self.node.config["policy"] = policy.name
        self.node.log.info("switched policy %s -> %s (from %s)", old, policy.name, msg.source or "?")


def parser() -> argparse.ArgumentParser:
    g = LOSGains()
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi policy", description="The policy service: obs in, action out. "
                                 "`koi policy push PATH` sends a policy to running services.")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--policy", default="los", metavar="los|mpc|PATH",
                     help="policy to serve: los, mpc (the look-ahead reference on the surrogate table; it also "
                          "subscribes the fish's pose and path), or a learned policy file (policy.pt or policy.onnx, "
                          "as --checkpoint / --onnx) (default: los)")
    src.add_argument("--checkpoint", metavar="PATH", help="serve this learned policy (policy.pt)")
    src.add_argument("--onnx", metavar="PATH", help="serve this learned policy (policy.onnx)")
    ap.add_argument("--name", help="policy name whose updates this service takes (default: the fish's name)")
    ap.add_argument("--model", metavar="FILE", help="surrogate table giving the actions X^m and, for LOS, "
                    "their turns (default: Table 1)")
    ap.add_argument("--los-delta", type=float, default=g.Delta, help=f"LOS look-ahead Delta, m (default {g.Delta})")
    ap.add_argument("--los-k", type=float, default=g.K, help=f"LOS turn gain K (default {g.K})")
    ap.add_argument("--mpc-horizon", type=int, default=MPCConfig().horizon,
                    help=f"MPC look-ahead, steps (7^H sequences; default {MPCConfig().horizon})")
    ap.add_argument("--los-sigma", type=float, default=g.sigma, help=f"ILOS integral gain sigma (default {g.sigma})")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["push"]:
        from koi.services.policy.push import main as push_main

        return push_main(argv[1:])
    ap = parser()
    args = ap.parse_args(argv)
    if args.los_delta <= 0:
        ap.error("--los-delta must be positive")
    if not 1 <= args.mpc_horizon <= 4:
        ap.error("--mpc-horizon must be 1..4 (7^H sequences each step)")
    try:
        model = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    except ModelError as exc:
        ap.exit(2, f"koi policy: error: {exc}\n")
    if args.policy not in POLICIES:  # a file: as --onnx or --checkpoint by its suffix
        if not os.path.isfile(args.policy):
            ap.error(f"--policy {args.policy}: give los, mpc, or a learned policy file (policy.pt / policy.onnx); "
                     "no such file")
        if args.policy.endswith(".onnx"):
            args.onnx = args.policy
        else:
            args.checkpoint = args.policy
    try:
        if args.checkpoint or args.onnx:
            policy = load_policy_file(args.checkpoint or args.onnx)
        elif args.policy == "mpc":
            policy = MPCPolicy(model, MPCConfig(horizon=args.mpc_horizon))
        else:
            policy = LOSPolicy(LOSGains(args.los_delta, args.los_k, args.los_sigma), model)
    except PolicyLoadError as exc:
        ap.exit(2, f"koi policy: error: {exc}\n")
    name = args.name or args.fish
    config = {"policy": policy.name, "source": args.checkpoint or args.onnx or args.policy, "name": name,
              "model": args.model or "embedded", "fish": args.fish, "prefix": args.prefix}
    if isinstance(policy, MPCPolicy):
        config["mpc"] = {"horizon": policy.cfg.horizon, "heading_weight": policy.cfg.heading_weight,
                         "Delta": policy.cfg.Delta}
    if isinstance(policy, LOSPolicy):
        config["gains"] = {"Delta": policy.gains.Delta, "K": policy.gains.K, "sigma": policy.gains.sigma}
    node = Node("policy", args, config, inline=True)
    svc = PolicyService(node, policy, model, name)
    node.state = svc.state
    return node.run()
