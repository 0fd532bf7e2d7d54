"""The vocabulary's effects as the physics fish's own effects block (`--engine physics`).

The physics fish has physical knobs, not kinematic ones, so each found effect is translated:

| found | physics fish | how |
| --- | --- | --- |
| current | current uniform, velocity (vx, vy) | as is (pickup_s is the physics fish's own: its body takes the water up) |
| pump_current | current pump (the circulation cell), speed = peak_speed, sense from the flow's direction in its region | as is (pickup_s likewise) |
| actuation_delay | delay = lag_s | as is (the CPG sees the command late) |
| battery_fade | battery: the amplitude_drop over t1 s that costs this fish fraction_lost of its distance over the recorded runs, frequency unchanged | found on it: the runs replayed under their recorded actions at ten drops in one batch, interpolated (a weaker beat costs the straight swim far more than the hard turns, a drop of 0.25 7 % on the hard turns and 18 % straight, and more in the first steps from rest) |
| actuator_bias | joint_bias (the same rest angle on the three joints) | scaled by the heading change per step that a joint bias makes on this fish, measured on it |
| table_misfit | added_drag on the head (speed_factor < 1) | the drag area that slows this fish's straight swim by speed_factor, found on it by the secant method |
| wall_effect | walls on (contact and near-wall thrust) | the defaults |

yaw_inertia, turn_speed_loss, speed_dependent_turning and table_misfit's per-action turn factors
have no knob in the physics fish: they are listed in `not_expressible` and left out.
"""

from __future__ import annotations

import math

import numpy as np

from koi.services.mismatch.reference import replay_distance
from koi.services.sim.experiment import physics_runs
from koi.services.sim.fishmodel import Battery, Current, FishModel, Walls

STRAIGHT = 3  # the action u = 0
PROBE_STEPS = 24


def _straight(model: FishModel, X, steps: int = PROBE_STEPS):
    poses = physics_runs(model, X, np.full((1, steps), STRAIGHT, dtype=np.int64))[0]
    dist = np.hypot(*(poses[-1, :2] - poses[steps // 2, :2])) / (steps - steps // 2)
    turn = float(np.unwrap(poses[:, 2])[-1] - np.unwrap(poses[:, 2])[steps // 2]) / (steps - steps // 2)
    return float(dist), turn


DROPS = np.linspace(0.0, 0.9, 10)
"""The beat's amplitude drops the battery's probe swims at once (one batch)."""


def battery_drop(fish: FishModel, X, fraction_lost: float, runs) -> float:
    """The beat's amplitude drop that costs `fish` fraction_lost of its distance over `runs` (each
    replayed from rest under its recorded actions, `reference.replay_distance`, up to its own last
    step): every run at every drop in DROPS in one batch, then interpolated."""
    dist = replay_distance(fish, X, runs, DROPS)
    lost = 1.0 - dist / dist[0]  # rises with the drop
    return float(np.interp(fraction_lost, np.maximum.accumulate(lost), DROPS))


def to_physics(fish: FishModel, X, effects: dict, h: float, runs) -> tuple[FishModel, list[str]]:
    """`fish` with the effects found set in its effects block, and the effects it cannot express.
    runs: the recorded runs (`data.RunData`) the effects were found on (a battery's speed lost is
    over what they did)."""
    changes: dict = {}
    missing = []
    for name, p in effects.items():
        if name == "current":
            changes["current"] = Current(kind="uniform", velocity=(p["vx"], p["vy"]))
        elif name == "pump_current":
            x0, x1, y0, y1 = p["region"]
            cx, cy = (x0 + x1) / 2 - fish.effects.tank[0] / 2, (y0 + y1) / 2 - fish.effects.tank[1] / 2
            d = p["direction"]
            sense = 1.0 if cx * math.sin(d) - cy * math.cos(d) >= 0 else -1.0
            changes["current"] = Current(kind="pump", speed=p["peak_speed"], sense=sense)
        elif name == "actuation_delay":
            changes["delay"] = float(min(p["lag_s"], 0.99 * h))
        elif name == "battery_fade":
            changes["battery"] = Battery(amplitude_drop=battery_drop(fish, X, p["fraction_lost"], runs), frequency_drop=0.0,
                                         over_s=float(max(p["t1"], 1.0)))
        elif name == "wall_effect":
            changes["walls"] = Walls()
        elif name == "actuator_bias":
            probe = 0.05
            _, t0 = _straight(fish, X)
            _, t1 = _straight(fish.with_effects(joint_bias=(probe,) * 3), X)
            gain = (t1 - t0) / probe
            if abs(gain) > 1e-4:
                changes["joint_bias"] = (float(p["rad_per_step"] / gain),) * 3
            else:
                missing.append("actuator_bias (a joint bias does not turn this fish)")
        elif name == "table_misfit":
            sf = p["speed_factor"]
            if p.get("actions"):
                missing.append("table_misfit's per-action turn factors")
            if sf < 1:
                d0, _ = _straight(fish, X)
                target = sf * d0
                lo, hi = 0.0, 0.002
                dlo, dhi = d0, _straight(fish.with_effects(added_drag=hi), X)[0]
                for _ in range(4):  # secant on the drag area
                    if abs(dhi - dlo) < 1e-9:
                        break
                    nxt = max(0.0, hi + (target - dhi) * (hi - lo) / (dhi - dlo))
                    lo, dlo = hi, dhi
                    hi, dhi = nxt, _straight(fish.with_effects(added_drag=nxt), X)[0]
                changes["added_drag"] = float(hi)
            elif sf > 1:
                missing.append("table_misfit's speed_factor above 1 (the physics fish has no knob that adds thrust)")
        else:
            missing.append(name)
    return fish.with_effects(**changes), missing
