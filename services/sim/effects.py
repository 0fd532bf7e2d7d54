"""Effects the surrogate table leaves out, as a pure step (the vocabulary `koi mismatch` names).

A surrogate model file (schema 2) may carry a top-level `effects` object keyed by these names;
each value holds the effect's parameters (SI units, tank frame, heading counter-clockwise +):

| name | parameters | what it does to one step of h seconds |
| --- | --- | --- |
| `current` | `vx`, `vy` (m/s), `pickup_s` (s, default 0) | a uniform water current drifts the fish; a fish released at rest takes it up over `pickup_s` (below) |
| `pump_current` | `peak_speed` (m/s), `direction` (rad), `region` [xmin, xmax, ymin, ymax] (m), `falloff_m`, `shape` ("jet" or "cell"), `pickup_s` (s, default 0) | a jet: flow of `peak_speed` towards `direction` inside `region`, fading over `falloff_m` outside it; a cell: the tank's circulation cell (stream function sin(pi x/Lx) sin(pi y/Ly)) whose strongest flow, `peak_speed`, is in `region` going towards `direction`; taken up over `pickup_s` as `current` |
| `actuation_delay` | `lag_s` (s, < h) | a command acts `lag_s` late: the step's first `lag_s` moves under the previous command |
| `yaw_inertia` | `carry` (-1..1) | the step turns (1 - carry) of its own turn plus carry of the previous step's turn; a negative carry is a recoil: the step turns more than its own entry and gives part of the previous step's turn back (either way a held input turns its table entry per step) |
| `turn_speed_loss` | `loss_per_rad` (1/rad) | the step's arc shrinks by the factor 1 - loss_per_rad |turn| |
| `speed_dependent_turning` | `gain` | the turn scales with (v/V_max)^gain: a fish still speeding up turns less |
| `wall_effect` | `band_m` (m), `slowdown` (0..1), `push_speed` (m/s) | within `band_m` of a wall the arc shrinks by up to `slowdown` (at the wall, linearly to 0 at the band's edge) and the fish is pushed away from it at up to `push_speed` |
| `battery_fade` | `fraction_lost` (0..1), `t0`, `t1` (s of session), `turn_share` (default 1) | the arc falls linearly by `fraction_lost` from session time t0 to t1, then stays; the turn falls by `turn_share` x `fraction_lost` (1: turns fade with the speed; 0: they keep their size, as where turning comes from the beat's offset, which a weaker beat keeps) |
| `actuator_bias` | `rad_per_step` (rad per step), `slip_rad` (rad, default 0) | every step turns this much more; with `slip_rad` the fish also swims that far off its heading (its track's chord turned by `slip_rad` about the step's start, + counter-clockwise: a body bent by a biased joint points its head off the way it goes) |
| `table_misfit` | `speed_factor`, `actions` [{`m`, `turn_factor`}] | every arc is scaled by speed_factor, action m's turn by its turn_factor |

A fish is released at rest in the tank at each reset, so the water has to speed it up before it
drifts with it: the drift is the water's velocity times 1 - exp(-(t / pickup_s)^2), t the time since
the run's reset (s; k h into step k). With pickup_s = 0 the drift is there at once. (A body taken
up by the water through a drag that grows with the slip speed starts slowly, then closes in: the
physics fish, released in a 1.35 cm/s current, drifts at 23 % of it 1.75 s after the reset, 71 %
after 4.25 s and 97 % after 8.25 s, that is pickup_s = 3.7 s to within a few tenths.)

`advance` applies them to a batch in any array namespace (numpy for `koi mismatch` and analysis;
torch for the batched trainer) or to one fish on plain floats (the sim's `SurrogateFish`): one
implementation of the corrected step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from koi.services.arrays import array_namespace, dtype_of

from koi.services.guidance.curves import TANK
from koi.services.sim.surrogate import arc_pose, ramp_factor, step_increments

VOCABULARY = ("current", "pump_current", "actuation_delay", "yaw_inertia", "turn_speed_loss",
              "speed_dependent_turning", "wall_effect", "battery_fade", "actuator_bias", "table_misfit")
"""The names of the effects, exactly as model files and mismatch.json spell them."""
TANK_BOUND = ("pump_current", "wall_effect")
"""The effects that belong to the tank (its pump, its walls): a path in open water has neither."""

PARAMS = {
    "current": {"vx": 0.0, "vy": 0.0, "pickup_s": 0.0},
    "pump_current": {"peak_speed": 0.0, "direction": 0.0, "region": [0.0, TANK[0], 0.0, TANK[1]], "falloff_m": 0.1,
                     "shape": "jet", "pickup_s": 0.0},
    "actuation_delay": {"lag_s": 0.0},
    "yaw_inertia": {"carry": 0.0},
    "turn_speed_loss": {"loss_per_rad": 0.0},
    "speed_dependent_turning": {"gain": 0.0},
    "wall_effect": {"band_m": 0.2, "slowdown": 0.0, "push_speed": 0.0},
    "battery_fade": {"fraction_lost": 0.0, "t0": 0.0, "t1": 600.0, "turn_share": 1.0},
    "actuator_bias": {"rad_per_step": 0.0, "slip_rad": 0.0},
    "table_misfit": {"speed_factor": 1.0, "actions": []},
}
"""Each effect's parameters and the value that leaves the step unchanged."""


class EffectsError(ValueError):
    """An effects block that cannot be used; the text names the effect and the problem."""


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Effects:
    """The effects that are on: {name: {param: value}} with every parameter filled in."""

    on: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, body, where: str = "effects") -> "Effects":
        """Parse and check an `effects` object; raises EffectsError naming the problem."""
        if body is None:
            return cls()
        if not isinstance(body, dict):
            raise EffectsError(f"{where} must be an object keyed by effect name")
        out = {}
        for name, params in body.items():
            if name not in PARAMS:
                raise EffectsError(f"{where}: unknown effect {name!r} (known: {', '.join(VOCABULARY)})")
            if not isinstance(params, dict):
                raise EffectsError(f"{where}.{name} must be an object of parameters")
            unknown = sorted(set(params) - set(PARAMS[name]))
            if unknown:
                raise EffectsError(f"{where}.{name}: unknown parameter(s) {', '.join(unknown)} "
                                   f"(known: {', '.join(PARAMS[name])})")
            full = {**PARAMS[name], **params}
            for key, v in full.items():
                default = PARAMS[name][key]
                if key == "region":
                    if not (isinstance(v, list) and len(v) == 4 and all(_number(c) for c in v) and v[0] < v[1] and v[2] < v[3]):
                        raise EffectsError(f"{where}.{name}.region must be [xmin, xmax, ymin, ymax] with min < max")
                    full[key] = [float(c) for c in v]
                elif key == "shape":
                    if v not in ("jet", "cell"):
                        raise EffectsError(f"{where}.{name}.shape must be 'jet' or 'cell', got {v!r}")
                elif key == "actions":
                    if not isinstance(v, list) or not all(
                            isinstance(a, dict) and set(a) == {"m", "turn_factor"} and isinstance(a["m"], int)
                            and not isinstance(a["m"], bool) and 0 <= a["m"] < 7 and _number(a["turn_factor"]) for a in v):
                        raise EffectsError(f"{where}.{name}.actions must be a list of {{\"m\": 0..6, \"turn_factor\": number}}")
                    full[key] = [{"m": a["m"], "turn_factor": float(a["turn_factor"])} for a in v]
                elif isinstance(default, float):
                    if not _number(v):
                        raise EffectsError(f"{where}.{name}.{key} must be a finite number, got {v!r}")
                    full[key] = float(v)
            out[name] = full
        e = cls(out)
        problems = e.check()
        if problems:
            raise EffectsError(f"{where}: " + "; ".join(problems))
        return e

    def without(self, names) -> "Effects":
        """These effects with `names` off."""
        return Effects({k: v for k, v in self.on.items() if k not in names})

    @property
    def per_fish(self) -> bool:
        """Whether some parameter is held per fish (an array over the batch, as the batched trainer's
        randomised recoil) instead of one number for every fish."""
        return any(getattr(v, "ndim", 0) > 0 for p in self.on.values() for v in p.values())

    def take(self, idx) -> "Effects":
        """These effects for a batch re-indexed by idx (an index array into the fish): every
        parameter held per fish is taken at idx, the others stay."""
        return Effects({n: {k: v[idx] if getattr(v, "ndim", 0) > 0 else v for k, v in p.items()}
                        for n, p in self.on.items()})

    def check(self, h: float = 0.5) -> list[str]:
        p = []
        g = self.on.get
        if "actuation_delay" in self.on and not 0 <= g("actuation_delay")["lag_s"] < h:
            p.append(f"actuation_delay.lag_s must be in [0, {h}) s")
        if "yaw_inertia" in self.on and not -1 < g("yaw_inertia")["carry"] < 1:
            p.append("yaw_inertia.carry must be in (-1, 1) (negative: a recoil)")
        if "battery_fade" in self.on:
            b = g("battery_fade")
            if not 0 <= b["fraction_lost"] < 1 or b["t1"] <= b["t0"]:
                p.append("battery_fade: fraction_lost must be in [0, 1) and t1 > t0")
            if not 0 <= b["turn_share"] * b["fraction_lost"] < 1 or b["turn_share"] < 0:
                p.append("battery_fade: turn_share must be >= 0 with turn_share * fraction_lost < 1")
        if "wall_effect" in self.on:
            w = g("wall_effect")
            if w["band_m"] <= 0 or not 0 <= w["slowdown"] <= 1:
                p.append("wall_effect: band_m must be > 0 and slowdown in [0, 1]")
        if "pump_current" in self.on and g("pump_current")["falloff_m"] <= 0:
            p.append("pump_current.falloff_m must be > 0")
        for name in ("current", "pump_current"):
            if name in self.on and g(name)["pickup_s"] < 0:
                p.append(f"{name}.pickup_s must be >= 0")
        if "actuator_bias" in self.on and not abs(g("actuator_bias")["slip_rad"]) < math.pi / 2:
            p.append("actuator_bias.slip_rad must be within (-pi/2, pi/2) rad")
        if "table_misfit" in self.on and g("table_misfit")["speed_factor"] <= 0:
            p.append("table_misfit.speed_factor must be > 0")
        return p

    def to_dict(self) -> dict:
        return {name: dict(params) for name, params in self.on.items()}

    def names(self) -> list[str]:
        return [n for n in VOCABULARY if n in self.on]

    def __bool__(self) -> bool:
        return bool(self.on)


def pump_velocity(x, y, p: dict, tank=TANK):
    """The pump current's velocity (m/s, tank frame) at positions x, y (m)."""
    xp = array_namespace(x)
    speed, direction = p["peak_speed"], p["direction"]
    x0, x1, y0, y1 = p["region"]
    if p["shape"] == "cell":
        Lx, Ly = tank
        cx, cy = (x0 + x1) / 2 - Lx / 2, (y0 + y1) / 2 - Ly / 2
        sense = 1.0 if cx * math.sin(direction) - cy * math.cos(direction) >= 0 else -1.0
        u = sense * speed * xp.sin(math.pi * x / Lx) * xp.cos(math.pi * y / Ly)
        v = -sense * speed * (Ly / Lx) * xp.cos(math.pi * x / Lx) * xp.sin(math.pi * y / Ly)
        return u, v
    dx = xp.maximum(xp.maximum(x0 - x, x - x1), 0.0 * x)
    dy = xp.maximum(xp.maximum(y0 - y, y - y1), 0.0 * y)
    w = xp.exp(-(dx * dx + dy * dy) / (2 * p["falloff_m"] ** 2))
    return speed * math.cos(direction) * w, speed * math.sin(direction) * w


def wall_weight(x, y, band: float, tank=TANK):
    """How near the nearest wall is, 1 at the wall falling linearly to 0 at `band` (m) from it, and
    the unit normal (nx, ny) pointing away from that wall into the water."""
    xp = array_namespace(x)
    d = xp.stack([x, tank[0] - x, y, tank[1] - y], axis=-1)
    i = xp.argmin(d, axis=-1)
    dmin = xp.min(d, axis=-1)
    w = xp.clip(1.0 - dmin / band, 0.0, 1.0)
    nx = xp.where(i == 0, 1.0, xp.where(i == 1, -1.0, 0.0)) + 0.0 * x
    ny = xp.where(i == 2, 1.0, xp.where(i == 3, -1.0, 0.0)) + 0.0 * y
    return w, nx, ny


def pickup(t, pickup_s: float):
    """The share of the water's velocity a fish released at rest t s ago (scalar or array) drifts
    with: 1 - exp(-(t / pickup_s)^2); 1 with pickup_s = 0."""
    if pickup_s <= 0:
        return 1.0 + 0.0 * t
    xp = array_namespace(t)
    return 1.0 - xp.exp(-(t / pickup_s) ** 2)


def _drift_velocity(x, y, eff: Effects, t_run):
    """Velocity of the fish's drift (m/s) at (x, y), t_run s after the run's reset: the currents',
    as far as the fish has taken them up, plus the wall's push."""
    xp = array_namespace(x)
    vx, vy = 0.0 * x, 0.0 * y
    if "current" in eff.on:
        c = eff.on["current"]
        g = pickup(t_run, c["pickup_s"])
        vx, vy = vx + c["vx"] * g, vy + c["vy"] * g
    if "pump_current" in eff.on:
        pc = eff.on["pump_current"]
        u, v = pump_velocity(x, y, pc)
        g = pickup(t_run, pc["pickup_s"])
        vx, vy = vx + u * g, vy + v * g
    if "wall_effect" in eff.on and eff.on["wall_effect"]["push_speed"] != 0:
        we = eff.on["wall_effect"]
        w, nx, ny = wall_weight(x, y, we["band_m"])
        vx, vy = vx + we["push_speed"] * w * nx, vy + we["push_speed"] * w * ny
    del xp
    return vx, vy


def increments(k, m, D, A, ramp_base: float, eff: Effects, x, y, t_session, turn_prev):
    """Arc length (m) and turn (rad) of step k under action m with the effects that act on the step's
    own motion (all but the delay and the drift), for a fish at (x, y) at session time t_session (s)
    whose previous step turned turn_prev (rad). m < 0 means no command: no motion."""
    xp = array_namespace(k, m)  # SCALAR for one fish's plain numbers
    m_safe = xp.where(m < 0, 0 * m + 3, m)
    s, a = step_increments(k, m_safe, D, A, ramp_base)
    on = eff.on
    if "table_misfit" in on:
        tm = on["table_misfit"]
        s = s * tm["speed_factor"]
        for entry in tm["actions"]:
            a = xp.where(m_safe == entry["m"], a * entry["turn_factor"], a)
    if "speed_dependent_turning" in on:
        r = ramp_factor(k, ramp_base, dtype_of(s))
        a = a * r ** on["speed_dependent_turning"]["gain"]
    if "battery_fade" in on:
        b = on["battery_fade"]
        ramp = xp.clip((t_session - b["t0"]) / (b["t1"] - b["t0"]), 0.0, 1.0)
        s = s * (1.0 - b["fraction_lost"] * ramp)
        a = a * (1.0 - b["turn_share"] * b["fraction_lost"] * ramp)
    if "actuator_bias" in on:
        a = a + on["actuator_bias"]["rad_per_step"]
    if "yaw_inertia" in on:
        c = on["yaw_inertia"]["carry"]
        a = (1.0 - c) * a + c * turn_prev
    if "turn_speed_loss" in on:
        s = s * xp.clip(1.0 - on["turn_speed_loss"]["loss_per_rad"] * xp.abs(a), 0.0, None)
    if "wall_effect" in on and on["wall_effect"]["slowdown"] != 0:
        we = on["wall_effect"]
        w, _, _ = wall_weight(x, y, we["band_m"])
        s = s * (1.0 - we["slowdown"] * w)
    none = m < 0
    return xp.where(none, 0.0 * s, s), xp.where(none, 0.0 * a, a)


@dataclass
class StepState:
    """What a step needs besides the pose: k (step index in the run), m_prev (the previous step's
    action, -1 before the first), turn_prev (rad, the previous step's turn), t_session (s)."""

    k: object
    m_prev: object
    turn_prev: object
    t_session: object


def turn_about(x, y, x0, y0, c, s):
    """Positions (x, y) turned about (x0, y0) by the angle whose cosine and sine are c, s (any
    namespace: plain floats, numpy, torch)."""
    dx, dy = x - x0, y - y0
    return x0 + c * dx - s * dy, y0 + s * dx + c * dy


def advance(x, y, yaw, m, st: StepState, D, A, ramp_base: float, h: float, eff: Effects, tau=1.0):
    """The pose a fraction tau (scalar or array, 0..1) through step st.k under action m, from the
    step's start pose (x, y, yaw), and the step's whole turn (rad, for the next step's turn_prev).

    Without effects it is exactly the surrogate's step (eq. 6-7). Arrays of any common batch shape."""
    xp = array_namespace(x)
    args = (st.k, m, D, A, ramp_base, eff, x, y, st.t_session, st.turn_prev)
    s, a = increments(*args)
    if not eff:
        return (*arc_pose(x, y, yaw, s, a, tau), a)
    lag = eff.on.get("actuation_delay", {}).get("lag_s", 0.0) / h
    if lag > 0:
        s0, a0 = increments(st.k, st.m_prev, D, A, ramp_base, eff, x, y, st.t_session, st.turn_prev)
        f0 = xp.clip(tau + 0.0 * x, 0.0, lag)
        x1, y1, yaw1 = arc_pose(x, y, yaw, s0, a0, f0)
        f1 = xp.clip(tau - lag + 0.0 * x, 0.0, None)
        xe, ye, yawe = arc_pose(x1, y1, yaw1, s, a, f1)
        turn = lag * a0 + (1 - lag) * a
    else:
        xe, ye, yawe = arc_pose(x, y, yaw, s, a, tau)
        turn = a
    slip = eff.on.get("actuator_bias", {}).get("slip_rad", 0.0)
    if slip != 0:  # the track's chord turned by the slip about the step's start (a constant crab angle)
        xe, ye = turn_about(xe, ye, x, y, math.cos(slip), math.sin(slip))
    if any(n in eff.on for n in ("current", "pump_current", "wall_effect")):
        # the water's drift, trapezoidal along the step's path
        dt = tau * h
        t0 = (st.k + 0.0 * x) * h  # s since the reset, in x's type and shape
        u0, v0 = _drift_velocity(x, y, eff, t0)
        u1, v1 = _drift_velocity(xe, ye, eff, t0 + dt)
        xe, ye = xe + 0.5 * (u0 + u1) * dt, ye + 0.5 * (v0 + v1) * dt
    return xe, ye, yawe, turn
