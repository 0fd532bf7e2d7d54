"""Lab sessions on a virtual clock, written as the recorder writes them: the test bed of `koi mismatch`.

One session is `runs` closed-loop path-following runs (LOS by default) in the 3 x 2 m tank, timed as
the lab's loop is: guidance's step clock ticks every h from the reset; at a tick it takes the
newest camera pose that has arrived (exposure `latency` earlier or more), the policy answers and the
action is stamped `loop_latency` after the tick; the fish moves under each action from its stamp
on (the surrogate's arc for that step, or the physics fish). The overhead camera sees the fish at
25 Hz on the session clock with Gaussian noise, drops frames, and a tracker's filter lag (each
reported pose blends `filter_lag` of the previous one); the surrogate fish's head yaws with the
tail beat (`wobble_rad`, a sine of period 2h in step with the beat). A run ends as guidance ends it
(off the path, end of the path, time out); the fish is then carried to the next run's start: the
camera sees it at rest for a second, then nothing until the reset `gap_s` later. The physics fish
with walls is put in the water whole: a start that would leave part of its body in a wall is moved
straight off that wall (`released`).

The MCAP file has the recorder's layout (channel per key, msgpack, Koi metadata) with pose, obs,
action, path and reset; poses carry no k, run or t and have source "camera-sim", as a tracker's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from koi.proto import Action, Keys, Obs, Pose, Reset, encode
from koi.proto.messages import Path as PathMsg
from koi.services.angles import wrap_angle
from koi.services.guidance.curves import CurveSpec, episode_curve
from koi.services.guidance.follower import Follower
from koi.services.policy.base import hand_s_left
from koi.services.policy.los import LOSPolicy
from koi.services.record.mcapfile import SESSION_METADATA, McapSink
from koi.services.sim.camera import FRAME_PERIOD, CameraSpec
from koi.services.sim.engines import make_fish
from koi.services.sim.fishmodel import FishModel
from koi.services.sim.surrogate import SurrogateModel

LAB_CAMERA = CameraSpec(pos_sigma=0.003, yaw_sigma=0.02, latency=0.04, drop=0.02)
RELEASE_CLEARANCE = 0.02
"""How far (m) the physics fish's body is kept from the walls where it is released, beyond its
contact half width."""


def released(start: tuple, spec: "SessionSpec") -> tuple:
    """Where the fish is put in the water for a run that should start at `start` (x, y, yaw): there,
    unless it is the physics fish with walls and part of its body (nose to tail tip, straight) would
    be in a wall; then moved straight away from the wall until the whole body is in the water, as a
    lab puts a fish in (a start near a wall otherwise had the contact springs throw the fish out)."""
    walls = spec.fish_model.effects.walls if spec.engine == "physics" and spec.fish_model is not None else None
    if walls is None:
        return start
    from koi.services.sim.physics import PhysicsFish

    body = PhysicsFish(1, spec.fish_model)
    body.reset(*start)
    pts = np.asarray(body.points())[0]  # [5, 2] m
    lo = walls.half_width + RELEASE_CLEARANCE
    out = list(start)
    for axis, size in enumerate(spec.fish_model.effects.tank):
        out[axis] += max(lo - pts[:, axis].min(), 0.0) - max(pts[:, axis].max() - (size - lo), 0.0)
    return tuple(float(v) for v in out)


@dataclass
class SessionSpec:
    """What one generated session is (units: s, m, rad)."""

    runs: int = 20
    engine: str = "surrogate"  # surrogate | physics
    model: SurrogateModel = field(default_factory=SurrogateModel.default)  # the fish's table (+ effects) / X^m
    fish_model: FishModel | None = None  # physics engine: the fish (+ its effects)
    policy_model: SurrogateModel | None = None  # the table LOS plans with (default: model without effects)
    camera: CameraSpec = LAB_CAMERA
    filter_lag: float = 0.3  # share of the previous reported pose in each report (tracker filter)
    wobble_rad: float = 0.03  # surrogate engine: head yaw amplitude with the tail beat
    loop_latency: float = 0.02  # action stamp after the step tick
    gap_s: tuple = (4.0, 8.0)  # between runs (fish carried to the next start)
    curve: str = "paper"
    margin: float = 0.3  # curves keep this far from the walls, m (CurveSpec.margin)
    k_max: int = 60
    seed: int = 0
    fish: str = "fish1"
    prefix: str = "koi"


CHUNK_BYTES = 64 << 10  # uncompressed bytes per chunk of a generated session


def generate(spec: SessionSpec, out: Path) -> dict:
    """Write one session to `out` (.mcap) and return a summary (runs, steps, frames, duration)."""
    rng = np.random.default_rng([spec.seed, 11])
    keys = Keys(spec.prefix)
    key = lambda topic: keys.fish(spec.fish, topic)  # noqa: E731
    # chunks cut by size only (the recorder's half-second wall-clock cut would make the file's
    # layout, and what a truncated copy keeps, depend on how fast this machine writes)
    sink = McapSink(Path(out), keys, chunk_seconds=math.inf, chunk_bytes=CHUNK_BYTES)
    sink.metadata(SESSION_METADATA, {"prefix": spec.prefix, "generator": "koi.services.mismatch.sessions",
                                     "engine": spec.engine, "seed": spec.seed})
    table = spec.model
    plan = spec.policy_model or replace(table, effects=type(table.effects)())
    fish = make_fish(spec.engine, table, spec.fish_model)
    policy = LOSPolicy(model=plan)
    h, cam = table.h, spec.camera
    seqs = {"pose": 0}

    def put(topic, msg, stamp):
        sink.add(key(topic), encode(msg), int((stamp + 0.002) * 1e9), int(stamp * 1e9), 0)

    t = 0.0  # session clock, s
    frame = 0
    reported = None  # the tracker's last reported pose (filter lag)
    arrived: list = []  # (arrival time, pose) the step clock may use
    n_steps = 0

    def camera_frame(t_exp, x, y, yaw, beat_phase):
        nonlocal reported
        if spec.engine == "surrogate" and spec.wobble_rad:
            yaw = yaw + spec.wobble_rad * math.sin(math.pi * beat_phase)
        if rng.random() < cam.drop:
            return
        z = (x + cam.pos_sigma * rng.standard_normal(), y + cam.pos_sigma * rng.standard_normal(),
             yaw + cam.yaw_sigma * rng.standard_normal())
        if reported is not None and spec.filter_lag > 0:
            a = spec.filter_lag
            dyaw = float(wrap_angle(np.float64(reported[2] - z[2])))
            z = ((1 - a) * z[0] + a * reported[0], (1 - a) * z[1] + a * reported[1], z[2] + a * dyaw)
        reported = z
        seqs["pose"] += 1
        p = Pose(fish=spec.fish, seq=seqs["pose"], stamp=t_exp, x=float(z[0]), y=float(z[1]),
                 yaw=float(wrap_angle(np.float64(z[2]))), source="camera-sim")
        arrived.append((t_exp + cam.latency, p))
        put("pose", p, t_exp)

    for run in range(spec.runs):
        P, start = episode_curve(spec.curve, spec.seed * 1000 + 17, run, CurveSpec(margin=spec.margin))
        start = released(start, spec)
        t_reset = t
        put("path", PathMsg(fish=spec.fish, id=f"run{run}", control_points=[list(map(float, c)) for c in P]), t_reset)
        put("reset", Reset(fish=spec.fish, run=run, x=start[0], y=start[1], yaw=start[2]), t_reset)
        fish.reset(run, *start)
        if hasattr(fish, "t_session"):
            fish.t_session = t_reset
        follower = Follower(P, h=h, k_max=spec.k_max)
        policy.reset()
        reported, arrived = None, []
        m_now, step_start = None, None  # action in force and when it began
        k = 0
        while True:
            tick = t_reset + k * h
            # frames up to the tick, under the action in force
            while frame * FRAME_PERIOD < tick - 1e-9:
                tf = frame * FRAME_PERIOD
                frame += 1
                if tf < t_reset:
                    continue
                if m_now is None:
                    x, y, yaw = fish.x, fish.y, fish.yaw
                    phase = 0.0
                else:
                    tau = (tf - step_start) / h
                    x, y, yaw = fish.pose_along(m_now, min(max(tau, 0.0), 1.0))
                    phase = (k - 1) + tau
                camera_frame(tf, x, y, yaw, phase)
            seen = [p for a, p in arrived if a <= tick + 1e-9]
            if not seen:
                z = (fish.x, fish.y, fish.yaw)
            else:
                z = (seen[-1].x, seen[-1].y, seen[-1].yaw)
            o = follower.observe(run, k, *z)
            put("obs", Obs(fish=spec.fish, run=run, k=k, stamp=tick + 0.005, t_a=o.t_a, v=o.v, d=o.d, alpha=o.alpha,
                           beta=o.beta, reward=o.reward, done=o.done, reason=o.reason, path_id=f"run{run}",
                           s_left=o.s_left, pose_seq=seen[-1].seq if seen else None), tick + 0.005)
            if o.done:
                break
            hand_s_left(policy, o.s_left)
            m = policy.act(o.t_a, o.v, o.d, o.alpha, o.beta)
            t_act = tick + spec.loop_latency
            # the step in force runs on to the action's stamp, then the new one starts
            if m_now is not None:
                while frame * FRAME_PERIOD < t_act - 1e-9:
                    tf = frame * FRAME_PERIOD
                    frame += 1
                    tau = (tf - step_start) / h
                    camera_frame(tf, *fish.pose_along(m_now, min(tau, 1.0)), (k - 1) + tau)
                fish.step(m_now)
                n_steps += 1
            put("action", Action(fish=spec.fish, run=run, k=k, stamp=t_act, m=int(m), u=float(table.X[m]),
                                 policy=policy.name), t_act)
            m_now, step_start = int(m), t_act
            k += 1
        # the run is over: the fish stops where it is; the camera sees it a second, then it is carried away
        t_end = t_reset + k * h
        rest = (fish.x, fish.y, fish.yaw) if m_now is None else fish.pose_along(m_now, min((t_end - step_start) / h, 1.0))
        while frame * FRAME_PERIOD < t_end + 1.0:
            tf = frame * FRAME_PERIOD
            frame += 1
            if tf >= t_end:
                camera_frame(tf, *rest, 0.0)
        t = t_end + float(rng.uniform(*spec.gap_s))
        frame = int(math.ceil(t / FRAME_PERIOD))
    sink.metadata(SESSION_METADATA, {"prefix": spec.prefix, "generator": "koi.services.mismatch.sessions",
                                     "engine": spec.engine, "seed": spec.seed, "runs": spec.runs})
    sink.close()
    return {"runs": spec.runs, "steps": n_steps, "frames": seqs["pose"], "duration_s": t}
