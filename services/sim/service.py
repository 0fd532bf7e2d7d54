"""`koi sim`: the simulated fish as a service.

Subscribes `<prefix>/<fish>/reset` and `<prefix>/<fish>/action`, publishes `<prefix>/<fish>/pose`.

Engines (`--engine`): `surrogate` (Table 1 or `--model FILE`, poses are the simulator's truth,
source "sim") and `physics` (the physics fish of `--fish-model FILE`, seen through the camera
model: noise, latency, dropped frames, source "camera-sim"; `--camera-*` set it, `--camera-off`
publishes the truth with source "sim"). The physics fish's inputs are the surrogate table's X^m.
A surrogate model with an `effects` block (schema 2, e.g. `koi mismatch`'s corrected.json) has
them applied to every step (`koi.services.sim.effects`); info config `effects` lists them.

Lockstep (`--lockstep`): a reset places the fish at rest and publishes pose 0 of the run; action k
of the current run moves the fish to pose k+1, published at once (with the camera's noise but
never dropped or delayed). Actions of another run or of a k already taken (or not yet reached)
are ignored and counted (`ignored.action`).

Real-time (default): the fish steps every h = 0.5 s from the reset. Step k moves under the
action in force: action k if it has arrived, else the latest one of the run (u = 0, m = 3,
before the first). An action arriving mid-step re-plans the rest of the step from the step's
start state, so with a latency under h the boundary poses equal lockstep's. An action of the next
step that comes up to 0.1 s before this sim's own boundary (a step clock elsewhere, guidance's
with a camera, ticked first) is kept and put in force at the boundary (`early.action`). Poses are published
at 25 Hz, as a camera sees them (dropped frames counted in `camera.dropped`), and at every step
boundary, that one carrying `k`; each is published `latency` seconds after its exposure.

Stopping (real time): the sim subscribes to obs. At the obs with `done` of the current run, or after
`--failsafe-s` seconds (default 1.0, 0 = off) without a valid action of the current run, the fish
stops: the physics fish's CPG amplitudes go to 0 (it coasts to rest), the surrogate fish stays
put. The stop is latched until the next reset, logged once and shown as info `state.stopped`
(`end_of_run` or `failsafe`); frames keep coming, without `k`.

Radio (`--radio`, real time and the physics engine only): the fish is driven by what its firmware
applies (`<prefix>/<fish>/applied`, from `koi radio emulate`), not by actions, so that policy ->
radio -> serial -> firmware -> physics fish -> camera runs with no hardware; the sim's own failsafe
timer is off (the radio and the emulator decide), and its poses are the camera's, without `k`
(guidance runs with `--step-clock`, as with a tracker).

Truth (`--truth`, real time, also with `--radio`): the same frames and step boundaries go out on
`<prefix>/<fish>/truth` instead, the truth with the joint angles (`joints`), source "sim", and
nothing on `pose`: a synthetic camera (`koi tracker --source synthetic:`) renders them and its
tracker publishes the poses (guidance runs with `--step-clock`).

Stalls (lockstep): when no action for the current step arrives for RESEND_S seconds (a policy
that restarted mid-run, say), the sim asks guidance's info whether the run has ended (its done
obs: `state.done`) and, unless it has, publishes the step's pose again, every RESEND_S seconds
until an action comes or the run ends; the stall is logged once. A lockstep sim does not
subscribe to obs: the done obs is the only one it would need, and hearing every obs cost the
loop a delivery and a decode each step (about 5 % of the lockstep loop's rate on 2 cores).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import deque

from koi.proto import Pose
from koi.services.runtime import Node, add_zenoh_flags, fish_infos
from koi.services.sim.camera import FRAME_PERIOD, SOURCE, Camera
from koi.services.sim.engines import RadioPhysicsFish, add_engine_flags, camera_spec, load_engine, make_fish
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.surrogate import ModelError, SurrogateModel
from koi.services.helpfmt import HelpFormatter

IDLE_M = 3
"""Action in force before a run's first action: u = 0."""
RESEND_S = 0.5
"""Lockstep: seconds without an action before the step's pose is sent again."""
ASK_S = 0.5
"""Lockstep: seconds a stalled sim waits for guidance's info (has the run ended?) before it
sends the step's pose again anyway."""
EARLY_S = 0.1
"""Real time: an action of the next step this close (s) before the step starts is kept for it."""


class SimService:
    def __init__(self, node: Node, model: SurrogateModel, lockstep: bool, engine: str = "surrogate",
                 fish_model: FishModel | None = None, camera: Camera | None = None, failsafe_s: float = 1.0,
                 radio: bool = False, truth: bool = False):
        self.node, self.model, self.lockstep = node, model, lockstep
        self.radio = radio
        self.truth = truth
        self.failsafe_s = failsafe_s
        self.stopped: str | None = None  # end_of_run | failsafe, latched until the next reset
        self.run_over = True  # no run yet, or its done obs was seen (lockstep: guidance said so)
        self.resets = 0  # resets so far: tells a stall's answer from guidance for an earlier run
        self.asking = False  # lockstep: a question to guidance (has the run ended?) is on its way
        self.last_action_at = 0.0  # time.monotonic() of the last valid action (or the reset)
        self.last_step_pose: Pose | None = None  # lockstep: the pose that starts the step waited for
        self.stalled = False
        self.engine = engine
        self.fish = RadioPhysicsFish(fish_model or FishModel.default()) if radio else make_fish(engine, model, fish_model)
        self.camera = camera
        self.source = SOURCE if camera else "sim"
        self.seq = 0
        self.m_in_force = IDLE_M
        self.early = None  # real time: the next step's action, come before the step (EARLY_S)
        self.t0: float | None = None  # real-time: Unix time of the reset
        self.next_frame = 0
        self.pending: deque = deque()  # real-time: (due Unix time, Pose) waiting out the latency
        self.started = time.time()  # the session clock's zero (effects: battery_fade)
        node.subscribe("reset", self.on_reset)
        if radio:
            node.subscribe("applied", self.on_applied)
            node.every(FRAME_PERIOD / 2, self.on_tick_radio)
            return
        node.subscribe("action", self.on_action)
        if lockstep:
            node.every(0.1, self.on_watch)
        else:
            node.subscribe("obs", self.on_obs)
            node.every(FRAME_PERIOD / 2, self.on_tick)

    def state(self) -> dict:
        f = self.fish
        return {"run": f.run, "k": f.k, "x": f.x, "y": f.y, "yaw": f.yaw, "lockstep": self.lockstep,
                "engine": self.engine, "stopped": self.stopped}

    def stop(self, reason: str) -> None:
        """Stop the fish (real time), latched until the next reset."""
        if self.stopped is not None:
            return
        self.stopped = reason
        if hasattr(self.fish, "stop"):
            self.fish.stop()
        self.node.counters[f"stopped.{reason}"] += 1
        self.node.log.info("run %d: fish stopped (%s) at step %d", self.fish.run, reason, self.fish.k)

    def publish_pose(self, x: float, y: float, yaw: float, t: float, k: int | None) -> None:
        """Publish the pose seen at simulated time t (through the camera if there is one); with
        --truth, the truth and the joint angles on `truth` instead."""
        if self.truth:
            self.seq += 1
            stamp = (self.t0 + t) if self.t0 is not None else time.time()
            joints = self.fish.joints() if hasattr(self.fish, "joints") else None
            self.node.publish("truth", Pose(self.node.fish, self.seq, stamp, x, y, yaw, "sim", k=k, run=self.fish.run,
                                            t=t, joints=joints))
            return
        delay = 0.0
        if self.camera:
            if k is None and self.camera.dropped():
                self.node.counters["camera.dropped"] += 1
                return
            x, y, yaw = self.camera.observe(x, y, yaw)
            delay = 0.0 if self.lockstep else self.camera.spec.latency
        self.seq += 1
        stamp = (self.t0 + t) if (self.t0 is not None and not self.lockstep) else time.time()
        pose = Pose(self.node.fish, self.seq, stamp, x, y, yaw, self.source, k=k, run=self.fish.run, t=t)
        if k is not None:
            self.last_step_pose = pose
        if delay > 0:
            self.pending.append((stamp + delay, pose))
        else:
            self.node.publish("pose", pose)

    def on_reset(self, msg, _key) -> None:
        self.fish.reset(msg.run, msg.x, msg.y, msg.yaw)
        self.m_in_force = IDLE_M
        self.early = None
        self.pending.clear()
        self.stopped, self.run_over, self.stalled = None, False, False
        self.resets += 1
        self.last_action_at = time.monotonic()
        self.node.log.info("reset: run %d at (%.3f, %.3f, %.3f)", msg.run, msg.x, msg.y, msg.yaw)
        if not self.lockstep:
            self.t0, self.next_frame = time.time(), 1
            if hasattr(self.fish, "t_session"):  # the surrogate's battery fade reads the session clock
                self.fish.t_session = time.time() - self.started
        self.publish_pose(self.fish.x, self.fish.y, self.fish.yaw, 0.0, None if self.radio else 0)

    def on_action(self, msg, _key) -> None:
        f = self.fish
        if (not self.lockstep and self.stopped is None and msg.run == f.run and msg.k == f.k + 1
                and self.t0 is not None and self.t0 + (f.k + 1) * self.model.h - time.time() < EARLY_S):
            # the next step's action, a moment before this sim's own boundary (a step clock
            # elsewhere ticked first): in force from that boundary
            self.early = msg
            self.last_action_at = time.monotonic()
            self.node.counters["early.action"] += 1
            return
        if msg.run != f.run or msg.k != f.k or self.stopped is not None:
            self.node.counters["ignored.action"] += 1
            self.node.log.debug("ignored action run %s k %s: the fish is in run %s step %s%s", msg.run, msg.k, f.run, f.k,
                                f", stopped ({self.stopped})" if self.stopped else "")
            return
        self.last_action_at = time.monotonic()
        if self.stalled:
            self.stalled = False
            self.node.log.info("run %d: action %d came, going on", f.run, f.k)
        if self.lockstep:
            f.step(msg.m)
            self.publish_pose(f.x, f.y, f.yaw, f.t, f.k)
        else:
            self.m_in_force = msg.m

    # --- radio ------------------------------------------------------------------------------------
    def on_applied(self, msg, _key) -> None:
        if self.t0 is not None:
            self.fish.advance_to(time.time() - self.t0)
        self.fish.command(msg.u, msg.mode)
        self.node.counters[f"applied.mode{msg.mode}"] += 1

    def on_tick_radio(self, now: float) -> None:
        """Radio: the camera's frames every 40 ms, the fish integrated up to each."""
        while self.pending and self.pending[0][0] <= now:
            self.node.publish("pose", self.pending.popleft()[1])
        if self.t0 is None:
            return
        while self.t0 + self.next_frame * FRAME_PERIOD <= now:
            t_frame = self.next_frame * FRAME_PERIOD
            self.fish.advance_to(t_frame)
            self.publish_pose(self.fish.x, self.fish.y, self.fish.yaw, t_frame, None)
            self.next_frame += 1

    def on_obs(self, msg, _key) -> None:
        """Real time (a lockstep sim does not subscribe to obs): the run's done obs stops the fish."""
        if msg.done and msg.run == self.fish.run:
            self.run_over = True
            self.stop("end_of_run")

    def on_watch(self, _now: float) -> None:
        """Lockstep: when no action has come for the step for RESEND_S, ask guidance whether the
        run has ended (on a thread of its own: the loop never waits on the bus); `_after_ask`
        then sends the step's pose again unless it has."""
        if self.run_over or self.asking or self.last_step_pose is None or self.last_step_pose.run != self.fish.run:
            return
        if time.monotonic() - self.last_action_at < RESEND_S:
            return
        self.asking = True
        threading.Thread(target=self._ask_guidance, args=(self.resets, self.fish.run), daemon=True,
                         name="sim-ask-guidance").start()

    def _ask_guidance(self, resets: int, run: int) -> None:
        try:
            infos = fish_infos(self.node.session, self.node.keys, "guidance", self.node.fish, timeout=ASK_S)
        except Exception:  # the session closing: no answer, as from a guidance that is not there
            infos = []
        ended = any(i.state.get("run") == run and i.state.get("done") is True for i in infos)
        self.node.call_soon(self._after_ask, resets, ended)

    def _after_ask(self, resets: int, ended: bool) -> None:
        """Guidance's answer (ended: it sent the run's done obs; False also when no guidance
        answered): latch the run's end, or send the step's pose again if the stall goes on."""
        self.asking = False
        if resets != self.resets or self.run_over:
            return  # a reset came meanwhile: the answer is about a run that is gone
        if ended:
            self.run_over = True
            return
        if time.monotonic() - self.last_action_at < RESEND_S:
            return  # the action came meanwhile
        if not self.stalled:
            self.stalled = True
            self.node.log.warning("run %d: no action for step %d for %.1f s; sending pose %d again every %.1f s",
                                  self.fish.run, self.fish.k, RESEND_S, self.fish.k, RESEND_S)
        self.node.counters["resent.pose"] += 1
        self.node.publish("pose", self.last_step_pose)
        self.last_action_at = time.monotonic()

    def on_tick(self, now: float) -> None:
        """Real-time: publish the frames and step boundaries that are due."""
        while self.pending and self.pending[0][0] <= now:
            self.node.publish("pose", self.pending.popleft()[1])
        if self.t0 is None:
            return
        if (self.stopped is None and self.failsafe_s > 0 and not self.run_over
                and time.monotonic() - self.last_action_at > self.failsafe_s):
            self.stop("failsafe")
        h, f = self.model.h, self.fish
        while True:
            t_frame = self.next_frame * FRAME_PERIOD
            t_step = (f.k + 1) * h
            t_next = min(t_frame, t_step)
            if self.t0 + t_next > now:
                return
            moving = self.stopped is None or hasattr(f, "stop")  # a stopped surrogate fish stays put
            if t_step <= t_frame + 1e-9:
                if moving:
                    f.step(self.m_in_force if self.stopped is None else IDLE_M)
                else:
                    f.k += 1
                if self.early is not None and (self.early.run, self.early.k) == (f.run, f.k):
                    self.m_in_force, self.early = self.early.m, None
                self.publish_pose(f.x, f.y, f.yaw, t_step, f.k if self.stopped is None else None)
                if abs(t_step - t_frame) < 1e-9:
                    self.next_frame += 1
            else:
                m = self.m_in_force if self.stopped is None else IDLE_M
                x, y, yaw = f.pose_along(m, (t_frame - f.t) / h) if moving else (f.x, f.y, f.yaw)
                self.publish_pose(x, y, yaw, t_frame, None)
                self.next_frame += 1


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi sim", description="The simulated fish (surrogate of Table 1, or the "
                                 "physics fish seen by a simulated camera): subscribes reset and action, publishes pose.")
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                    help="realtime: a step every h seconds of wall time (default); lockstep: a step on each action")
    ap.add_argument("--lockstep", action="store_const", dest="clock", const="lockstep", help="the same as --clock lockstep")
    ap.add_argument("--radio", action="store_true",
                    help="physics engine, real time: swim by what the fish's firmware applies (koi radio emulate's "
                         "applied) instead of by actions")
    ap.add_argument("--failsafe-s", type=float, default=1.0, metavar="S",
                    help="real time: stop the fish after S seconds without a valid action of its run (0: off)")
    ap.add_argument("--truth", action="store_true",
                    help="real time: publish the truth with the joint angles on <prefix>/<fish>/truth for a synthetic "
                         "camera (koi tracker --source synthetic:) and nothing on pose; no camera model")
    add_engine_flags(ap)
    add_zenoh_flags(ap)
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    args.lockstep = args.clock == "lockstep"
    try:
        model, fish_model = load_engine(args)
        spec = camera_spec(args)
    except (ModelError, FishModelError) as exc:
        print(f"koi sim: error: {exc}", file=sys.stderr)
        return 2
    if args.radio and (args.lockstep or args.engine != "physics"):
        print("koi sim: error: --radio needs --engine physics in real time (no --lockstep): the radio's commands "
              "come on the wall clock", file=sys.stderr)
        return 2
    if args.truth and args.lockstep:
        print("koi sim: error: --truth runs in real time (no --lockstep)", file=sys.stderr)
        return 2
    if args.truth:
        spec = None  # the synthetic camera sees the truth; its own noise is the renderer's
    if args.failsafe_s < 0:
        print("koi sim: error: --failsafe-s must be 0 (off) or a positive number of seconds", file=sys.stderr)
        return 2
    config = {"lockstep": args.lockstep, "radio": args.radio, "truth": args.truth, "failsafe_s": 0.0 if args.radio else args.failsafe_s,
              "engine": args.engine,
              "model": args.model or "embedded",
              "model_source": model.source, "fish": args.fish, "prefix": args.prefix}
    if args.engine == "surrogate":
        config["effects"] = model.effects.names()  # the model file's effects block, applied to every step
    if fish_model is not None:
        config.update(fish_model=args.fish_model or "embedded", fish_model_name=fish_model.name,
                      effects=fish_model.effects.on(), camera=spec.__dict__ if spec else None)
    node = Node("sim", args, config, inline=True)
    camera = Camera(spec, args.camera_seed) if spec else None
    svc = SimService(node, model, args.lockstep, args.engine, fish_model, camera, args.failsafe_s, args.radio,
                     args.truth)
    node.state = svc.state
    return node.run()
