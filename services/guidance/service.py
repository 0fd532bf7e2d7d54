"""`koi guidance`: turns poses into observations on the current path.

Subscribes `<prefix>/<fish>/path` and `<prefix>/<fish>/pose`, publishes `<prefix>/<fish>/obs`.
Each pose that starts a step (it carries `k` and `run`) becomes observation k of that run, with
the reward of pose k and termination. With `--step-clock` (for pose sources that do not number
steps, such as a tracker), guidance numbers the steps itself: a `reset` starts run `run` at
k = 0 on the next pose, and every h seconds after it the latest pose becomes observation k+1.

A pose of a run that has already ended (until a pose 0 starts that run number again), a k
already observed, or a pose that arrives before any path, is ignored and counted
(`ignored.pose`, `nopath.pose`).

Paths from the bus are bounded (`buspath`: at most 32 control points inside the tank with 0.5 m to
spare, at most 20 m long), so a refused path costs microseconds (`dropped.path`). A path that
arrives while a run is in progress (from its reset, or its pose 0, to guidance's `done` obs) is
refused and counted `ignored.path`, so a stray path cannot replace the live one mid-run; a run
whose poses stopped coming for RUN_STALE_S seconds no longer holds the path. Info
`state.path_id` changes only when a path is accepted.

Rejoining: a guidance that starts asks the task setter's queryable `<prefix>/<fish>/task`; if it
answers, guidance takes its path and rejoins the run in progress (the next pose of that run is its
next observation; with `--step-clock` the clock goes on from the run's reset stamp).

Stalls (lockstep): when a step's action does not come (a policy that restarted mid-run, say), the
lockstep sim sends the step's pose again every 0.5 s; guidance answers such a repeated pose (the
same run and seq as the pose of its last obs) with that obs again (`resent.obs`), so the policy
gets another chance; the stall is logged once, and its end when the next step's pose comes.
Guidance does not listen to actions: each message a Python service receives costs it about
0.25 ms of CPU, and the sim's re-sent pose already says that the action is missing. With a
real-time pose source nothing waits on an action: the next step's obs follows h seconds later.
"""

from __future__ import annotations

import argparse
import time

from koi.proto import Obs
from koi.services.guidance import buspath
from koi.services.guidance.follower import Follower
from koi.services.guidance.task import K_MAX
from koi.services.runtime import Node, add_zenoh_flags
from koi.services.helpfmt import HelpFormatter


RUN_STALE_S = 5.0
"""A run without a pose for this long no longer blocks a new path (its fish was taken out, say)."""


class GuidanceService:
    def __init__(self, node: Node, h: float, k_max: int, step_clock: bool):
        self.node, self.h, self.k_max = node, h, k_max
        self.follower: Follower | None = None
        self.path_id: str | None = None
        self.ended: set[int] = set()
        self.last: tuple[int, int] | None = None  # (run, k) of the last observation
        self.seq = 0
        self.last_pose_key: tuple[int, int] | None = None  # (run, seq) of the last pose observed
        self.in_run: int | None = None  # the run in progress: from its reset or pose 0 to its done obs
        self.run_active_at = 0.0  # time.monotonic() of the last sign of life of that run
        node.subscribe("path", self.on_path)
        node.subscribe("pose", self.on_pose)
        self.step_clock = step_clock
        self.clock_run: int | None = None
        self.clock_t0 = 0.0
        self.clock_k = -1
        self.latest_pose = None
        node.subscribe("reset", self.on_reset)
        self.last_obs: Obs | None = None
        self.stalled = False
        if step_clock:
            node.every(0.01, self.on_tick)
        self.ask_task()

    # --- rejoining ------------------------------------------------------------------------------
    def ask_task(self) -> None:
        """Ask the task setter for the task in force (answered on the loop when it replies)."""
        self.node.ask_task(self.rejoin)

    def rejoin(self, task) -> None:
        if self.follower is not None:
            return  # a path came meanwhile: that one is newer
        try:
            table = buspath.table(task.control_points)
            self.follower = Follower(task.control_points, h=self.h, k_max=self.k_max, table=table)
        except (ValueError, ArithmeticError, MemoryError) as exc:
            self.node.count_and_log("dropped.task", "task's path %s refused: %s", task.path_id, exc)
            return
        self.path_id = task.path_id
        self.node.counters["rejoined.task"] += 1
        if task.run is not None:
            self.in_run, self.run_active_at = task.run, time.monotonic()
            if self.step_clock and task.reset_stamp is not None:
                self.clock_run, self.clock_t0, self.clock_k = task.run, task.reset_stamp, task.k if task.k is not None else -1
        self.node.log.info("rejoined: path %s%s", task.path_id,
                           f", run {task.run} after step {task.k}" if task.run is not None else "")

    def state(self) -> dict:
        """path_id; run and k of the last obs; done: whether that obs ended its run (a lockstep sim
        asks before it sends a step's pose again: `koi.services.sim.service`)."""
        return {"path_id": self.path_id, "run": self.last[0] if self.last else None,
                "k": self.last[1] if self.last else None,
                "done": self.last is not None and self.last[0] in self.ended}

    def run_in_progress(self) -> bool:
        return self.in_run is not None and time.monotonic() - self.run_active_at < RUN_STALE_S

    def on_path(self, msg, _key) -> None:
        if self.run_in_progress():
            self.node.count_and_log("ignored.path", "ignored path %s: run %s is in progress (until its done obs)",
                                    msg.id, self.in_run)
            return
        try:
            table = buspath.table(msg.control_points)
            follower = Follower(msg.control_points, h=self.h, k_max=self.k_max, table=table)
        except (ValueError, ArithmeticError, MemoryError) as exc:
            self.node.count_and_log("dropped.path", "refused path %s: %s", msg.id, exc)
            return
        self.follower, self.path_id = follower, msg.id
        self.node.log.info("path %s: degree %d, %.2f m", msg.id, len(msg.control_points) - 1,
                           float(follower.table.length[0]))

    def on_pose(self, msg, _key) -> None:
        if self.step_clock:
            self.latest_pose = msg
            return
        if msg.k is None or msg.run is None:
            return  # a pose between steps: nothing to observe
        self.observe(msg.run, msg.k, msg)

    def observe(self, run: int, k: int, pose) -> None:
        if self.follower is None:
            self.node.counters["nopath.pose"] += 1
            return
        if not self.step_clock and self.last_pose_key == (run, pose.seq) and self.last == (run, k):
            self.resend(run, k)  # the same pose again: the lockstep sim's step waits for its action
            return
        if self.stalled and self.last is not None and self.last[0] == run and k > self.last[1]:
            self.stalled = False
            self.node.log.info("run %d: pose %d came, going on", run, k)
        self.last_pose_key = (run, pose.seq)
        if k == 0:  # pose 0 starts the run afresh, also a run number seen before
            self.ended.discard(run)
            if self.last is not None and self.last[0] == run:
                self.last = None
        if run in self.ended or (self.last is not None and self.last[0] == run and k <= self.last[1]):
            self.node.counters["ignored.pose"] += 1
            return
        o = self.follower.observe(run, k, pose.x, pose.y, pose.yaw)
        self.last = (run, k)
        self.in_run, self.run_active_at = run, time.monotonic()
        if o.done:
            self.ended.add(run)
            self.in_run = None
        self.seq += 1
        obs = Obs(self.node.fish, run, k, time.time(), o.t_a, o.v, o.d, o.alpha, o.beta, o.reward, o.done, o.reason,
                  self.path_id, seq=self.seq, s_left=o.s_left, pose_seq=pose.seq)
        self.node.publish("obs", obs)
        self.last_obs = obs

    # --- stalls ---------------------------------------------------------------------------------
    def resend(self, run: int, k: int) -> None:
        """The pose of the last obs came again (the lockstep sim's re-send: no action came for it):
        send that obs again, unless it ended the run."""
        o = self.last_obs
        if o is None or o.done or (o.run, o.k) != (run, k):
            self.node.counters["ignored.pose"] += 1
            return
        if not self.stalled:
            self.stalled = True
            self.node.log.warning("run %d: no action for obs %d (the sim sent its pose again); sending the obs again "
                                  "each time", run, k)
        self.node.counters["resent.obs"] += 1
        self.node.publish("obs", o)

    # --- step clock ---------------------------------------------------------------------------
    def on_reset(self, msg, _key) -> None:
        self.in_run, self.run_active_at = msg.run, time.monotonic()
        if self.step_clock:
            self.clock_run, self.clock_t0, self.clock_k = msg.run, time.time(), -1
            self.latest_pose = None

    def on_tick(self, now: float) -> None:
        if self.clock_run is None or self.latest_pose is None:
            return
        k_due = int((now - self.clock_t0) // self.h)
        if k_due > self.clock_k and (self.latest_pose.stamp >= self.clock_t0 or self.clock_k >= 0):
            self.clock_k = k_due if self.clock_k >= 0 else 0
            self.observe(self.clock_run, self.clock_k, self.latest_pose)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi guidance", description="Guidance: path + poses in, observations "
                                 "[t_a, v, d, alpha, beta] with reward and termination out.")
    ap.add_argument("--h", type=float, default=0.5, help="control step h, seconds (default 0.5)")
    ap.add_argument("--k-max", type=int, default=K_MAX, help=f"time limit in steps (default {K_MAX})")
    ap.add_argument("--clock", choices=("pose", "step"), default="pose",
                    help="pose: steps numbered by the poses' k (a sim's step poses; default); step: by a clock from "
                         "the reset, every h seconds, on the latest pose (a camera's poses carry no k)")
    ap.add_argument("--step-clock", action="store_const", dest="clock", const="step", help="the same as --clock step")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    args.step_clock = args.clock == "step"
    if args.h <= 0 or args.k_max <= 0:
        parser().error("--h and --k-max must be positive")
    config = {"h": args.h, "k_max": args.k_max, "step_clock": args.step_clock, "fish": args.fish,
              "prefix": args.prefix}
    node = Node("guidance", args, config, inline=True)
    svc = GuidanceService(node, args.h, args.k_max, args.step_clock)
    node.state = svc.state
    return node.run()
