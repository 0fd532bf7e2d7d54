"""`koi sim`: the simulated fish as a service.

Subscribes `<prefix>/<fish>/reset` and `<prefix>/<fish>/action`, publishes `<prefix>/<fish>/pose`.

Lockstep (`--lockstep`): a reset places the fish at rest and publishes pose 0 of the run; action k
of the current run moves the fish to pose k+1, published at once. Actions of another run or of a
k already taken (or not yet reached) are ignored and counted (`ignored.action`).

Real-time (default): the fish steps every h = 0.5 s from the reset. Step k moves along the arc of
the action in force: action k if it has arrived, else the latest one of the run (u = 0, m = 3,
before the first). An action arriving mid-step re-plans the rest of the step from the step's
start pose, so with a latency under h the boundary poses equal lockstep's. Poses are published
at 25 Hz along the arc, as a camera would see them, and at every step boundary, that one
carrying `k`.
"""

from __future__ import annotations

import argparse
import sys
import time

from proto import Pose
from services.runtime import Node, add_zenoh_flags
from services.sim.fish import SurrogateFish
from services.sim.surrogate import ModelError, SurrogateModel

FRAME_PERIOD = 0.04
"""Seconds between real-time poses (the camera's 25 Hz)."""
IDLE_M = 3
"""Action in force before a run's first action: u = 0."""


class SimService:
    def __init__(self, node: Node, model: SurrogateModel, lockstep: bool):
        self.node, self.model, self.lockstep = node, model, lockstep
        self.fish = SurrogateFish(model)
        self.seq = 0
        self.m_in_force = IDLE_M
        self.t0: float | None = None  # real-time: Unix time of the reset
        self.next_frame = 0
        node.subscribe("reset", self.on_reset)
        node.subscribe("action", self.on_action)
        if not lockstep:
            node.every(FRAME_PERIOD / 2, self.on_tick)

    def state(self) -> dict:
        f = self.fish
        return {"run": f.run, "k": f.k, "x": f.x, "y": f.y, "yaw": f.yaw, "lockstep": self.lockstep}

    def publish_pose(self, x: float, y: float, yaw: float, t: float, k: int | None) -> None:
        self.seq += 1
        self.node.publish("pose", Pose(self.node.fish, self.seq, time.time(), x, y, yaw, "sim",
                                       k=k, run=self.fish.run, t=t))

    def on_reset(self, msg, _key) -> None:
        self.fish.reset(msg.run, msg.x, msg.y, msg.yaw)
        self.m_in_force = IDLE_M
        self.node.log.info("reset: run %d at (%.3f, %.3f, %.3f)", msg.run, msg.x, msg.y, msg.yaw)
        if not self.lockstep:
            self.t0, self.next_frame = time.time(), 1
        self.publish_pose(self.fish.x, self.fish.y, self.fish.yaw, 0.0, 0)

    def on_action(self, msg, _key) -> None:
        f = self.fish
        if msg.run != f.run or msg.k != f.k:
            self.node.counters["ignored.action"] += 1
            return
        if self.lockstep:
            f.step(msg.m)
            self.publish_pose(f.x, f.y, f.yaw, f.t, f.k)
        else:
            self.m_in_force = msg.m

    def on_tick(self, now: float) -> None:
        """Real-time: publish the frames and step boundaries that are due."""
        if self.t0 is None:
            return
        h, f = self.model.h, self.fish
        while True:
            t_frame = self.next_frame * FRAME_PERIOD
            t_step = (f.k + 1) * h
            t_next = min(t_frame, t_step)
            if self.t0 + t_next > now:
                return
            if t_step <= t_frame + 1e-9:
                f.step(self.m_in_force)
                self.publish_pose(f.x, f.y, f.yaw, f.t, f.k)
                if abs(t_step - t_frame) < 1e-9:
                    self.next_frame += 1
            else:
                x, y, yaw = f.pose_along(self.m_in_force, (t_frame - f.t) / h)
                self.publish_pose(x, y, yaw, t_frame, None)
                self.next_frame += 1


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="koi sim", description="The simulated fish (surrogate of Table 1): "
                                 "subscribes reset and action, publishes pose.")
    ap.add_argument("--lockstep", action="store_true",
                    help="step on each action instead of every h seconds of wall time")
    ap.add_argument("--model", metavar="FILE", help="surrogate table (surrogate.json format; default: Table 1)")
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        model = SurrogateModel.load(args.model) if args.model else SurrogateModel.default()
    except ModelError as exc:
        print(f"koi sim: error: {exc}", file=sys.stderr)
        return 2
    config = {"lockstep": args.lockstep, "model": args.model or "embedded", "model_source": model.source,
              "fish": args.fish, "prefix": args.prefix}
    node = Node("sim", args, config)
    svc = SimService(node, model, args.lockstep)
    node.state = svc.state
    return node.run()
