"""The control loop in one process: surrogate fish, guidance and a policy, no bus.

The same pure cores the services run (`SurrogateFish`, `Follower`, a `Policy`), stepped in the
order the services step them over Zenoh; used by the LOS gain sweep, by tests that check the
distributed loop against it, and for analysis.
"""

from __future__ import annotations

import numpy as np

from koi.services.guidance import metrics
from koi.services.guidance.task import K_MAX
from koi.services.guidance.follower import Follower
from koi.services.policy.base import Policy, hand_s_left
from koi.services.sim.fish import SurrogateFish
from koi.services.sim.surrogate import SurrogateModel


def episode_record(control_points, start, steps: list[dict], reason: str | None) -> dict:
    """One episode of metrics.json from its steps (one per pose 0..K) and why it ended."""
    d = [s["d"] for s in steps]
    return {
        "curve": {"degree": len(control_points) - 1, "control_points": [list(map(float, p)) for p in control_points]},
        "start": {"x": start[0], "y": start[1], "yaw": start[2]},
        "steps": steps,
        **metrics.summary(d),
        "reason": reason,
        "reached_end": reason == "end_of_path",
    }


def observe_step(follower: Follower, run: int, k: int, x: float, y: float, yaw: float):
    """Guidance's observation of pose k and its metrics.json step (action not yet decided)."""
    o = follower.observe(run, k, x, y, yaw)
    return o, {"k": k, "x": x, "y": y, "yaw": yaw, "v": o.v, "d": o.d, "alpha": o.alpha, "beta": o.beta,
               "reward": o.reward, "m": None, "u": None}


def run_episode(model: SurrogateModel, control_points, start, policy: Policy, run: int = 0, k_max: int = K_MAX) -> dict:
    """Run one episode from `start` = (x, y, yaw) on the path and return its metrics.json record."""
    fish = SurrogateFish(model)
    follower = Follower(control_points, h=model.h, k_max=k_max)
    fish.reset(run, *start)
    policy.reset()
    pose_fed = getattr(policy, "needs_pose", False)
    if pose_fed:
        policy.set_path(control_points)
    steps = []
    while True:
        o, step = observe_step(follower, run, fish.k, fish.x, fish.y, fish.yaw)
        steps.append(step)
        if o.done:
            return episode_record(np.asarray(control_points), start, steps, o.reason)
        if pose_fed:
            policy.see_pose(fish.k, fish.x, fish.y, fish.yaw)
        hand_s_left(policy, o.s_left)
        m = policy.act(o.t_a, o.v, o.d, o.alpha, o.beta)
        step["m"], step["u"] = m, float(model.X[m])
        fish.step(m)


def run_episodes_physics(fish_model, table: SurrogateModel, tasks, camera_spec=None, camera_seed: int = 0,
                         k_max: int = K_MAX) -> list[dict]:
    """Episodes on the physics fish, all in one batch: tasks = [(control_points, start, policy)].

    Each fish is seen through the camera model (`camera_spec`, None for the truth) as the tracker
    would see it; guidance and the policy work on what the camera reports, as in the tank. A fish
    whose episode has ended swims on with u = 0 until the last one ends. A policy with `sees_fish`
    is handed the batch and its index (`see_fish(fish, i)`) before each decision: an analysis of
    what a controller that knew the fish's whole state could do (`bench/physics_headroom.py`), not
    something a deployed policy has. Returns one metrics.json record per task (poses in it are the
    camera's)."""
    from koi.services.sim.camera import Camera
    from koi.services.sim.physics import PhysicsFish
    from koi.services.angles import wrap_angle

    n = len(tasks)
    fish = PhysicsFish(n, fish_model)
    starts = np.array([t[1] for t in tasks], dtype=np.float64)
    fish.reset(starts[:, 0], starts[:, 1], starts[:, 2])
    camera = Camera(camera_spec, camera_seed) if camera_spec else None
    followers = [Follower(cp, h=table.h, k_max=k_max) for cp, _, _ in tasks]
    for cp, _, policy in tasks:
        policy.reset()
        if getattr(policy, "needs_pose", False):
            policy.set_path(cp)
    steps: list[list[dict]] = [[] for _ in range(n)]
    records: list[dict | None] = [None] * n
    k = 0
    while True:
        x, y, yaw = fish.pose()
        yaw = wrap_angle(yaw)
        if camera:
            x, y, yaw = camera.observe(x, y, yaw)
        u = np.zeros(n)
        for i, (cp, start, policy) in enumerate(tasks):
            if records[i] is not None:
                continue
            o, step = observe_step(followers[i], i, k, float(x[i]), float(y[i]), float(yaw[i]))
            steps[i].append(step)
            if o.done:
                records[i] = episode_record(np.asarray(cp), tuple(start), steps[i], o.reason)
                continue
            if getattr(policy, "needs_pose", False):
                policy.see_pose(k, float(x[i]), float(y[i]), float(yaw[i]))
            if getattr(policy, "sees_fish", False):  # an analysis policy that reads the fish's own state
                policy.see_fish(fish, i)
            hand_s_left(policy, o.s_left)
            m = policy.act(o.t_a, o.v, o.d, o.alpha, o.beta)
            step["m"], step["u"] = m, float(table.X[m])
            u[i] = table.X[m]
        if all(r is not None for r in records):
            break
        fish.step(u)
        k += 1
    return records
