"""The control loop in one process: surrogate fish, guidance and a policy, no bus.

The same pure cores the services run (`SurrogateFish`, `Tracker`, a `Policy`), stepped in the
order the services step them over Zenoh; used by the LOS gain sweep, by tests that check the
distributed loop against it, and for analysis.
"""

from __future__ import annotations

import numpy as np

from services.guidance import metrics
from services.guidance.task import K_MAX
from services.guidance.tracker import Tracker
from services.policy.base import Policy
from services.sim.fish import SurrogateFish
from services.sim.surrogate import SurrogateModel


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


def run_episode(model: SurrogateModel, control_points, start, policy: Policy, run: int = 0, k_max: int = K_MAX) -> dict:
    """Run one episode from `start` = (x, y, yaw) on the path and return its metrics.json record."""
    fish = SurrogateFish(model)
    tracker = Tracker(control_points, h=model.h, k_max=k_max)
    fish.reset(run, *start)
    policy.reset()
    steps = []
    while True:
        o = tracker.observe(run, fish.k, fish.x, fish.y, fish.yaw)
        step = {"k": fish.k, "x": fish.x, "y": fish.y, "yaw": fish.yaw, "v": o.v, "d": o.d,
                "alpha": o.alpha, "beta": o.beta, "reward": o.reward, "m": None, "u": None}
        steps.append(step)
        if o.done:
            return episode_record(np.asarray(control_points), start, steps, o.reason)
        m = policy.act(o.t_a, o.v, o.d, o.alpha, o.beta)
        step["m"], step["u"] = m, float(model.X[m])
        fish.step(m)
