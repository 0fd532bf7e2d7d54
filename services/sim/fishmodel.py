"""The physics fish's model file: one JSON file describes a fish (body, servos, calibration, the
effects that are on). `koi sim --engine physics --fish-model FILE`; the shipped default is
`physics_fish.json` (see it for the calibrated values and where each number comes from).

    {"schema": 1, "name": "...", "body": {...}, "servo": {...}, "dt": 0.01,
     "effects": {"current": {...}, "delay": 0.1, ...}, "calibration": {...}}

Every block and key is optional except "schema"; a missing key keeps the default below, an unknown
key is an error (a typo must not silently leave an effect off). Units: SI (m, kg, s, rad).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from importlib import resources

from koi.services.jsonfile import read_json
from koi.services.sim import cpg
from koi.services.guidance.curves import TANK

FISH_SCHEMA = 1


class FishModelError(ValueError):
    """A fish-model file that cannot be used; the text names the file and the problem."""


@dataclass(frozen=True)
class Body:
    """Per link 0 (head) .. 3 (peduncle and caudal fin)."""

    length: tuple = (0.20, 0.065, 0.065, 0.113)  # m; sums to 0.443 m (the paper's robot)
    mass: tuple = (0.61, 0.09, 0.08, 0.07)  # kg; sums to 0.85 kg
    height: tuple = (0.12, 0.07, 0.05, 0.04)  # mean depth of each link including fins, m
    fin_span: float = 0.3  # caudal fin span at the trailing edge, m (feeds Lighthill's m_TE)
    C_N: tuple = (1.0, 1.0, 1.0, 1.0)  # normal drag coefficients
    C_f: float = 0.004  # skin friction coefficient
    C_D_head: float = 0.2  # the head's form drag on A_front
    A_front: float = 0.0045  # frontal area, m^2
    beta: float = 1.0  # Lighthill's added-mass factor
    axial_ratio: float = 0.07  # axial over lateral added mass
    w_sep: float = 0.05  # separation scale of the fin's normal velocity, m/s (0: no saturation)
    stall_angle: float = 0.0  # the fin's stall angle of attack, rad: the separation scale grows by |u_te| tan(this)


@dataclass(frozen=True)
class Servo:
    """The joints' R/C servos (`physics.PhysicsFish.servo_torque`): a DC motor behind gears,
    driven by a position controller whose voltage saturates at the supply."""

    stall_torque: float = 0.14  # torque at rest and full drive, N m
    no_load_speed: float = 8.7  # speed at full drive and no load, rad/s
    gain: float = 6.0  # drive per position error, 1/rad: full drive beyond 1/6 rad
    inertia: float = 0.002  # the motor's rotor inertia seen at the output (x gear ratio^2), kg m^2
    bias: tuple = (0.0, 0.0, 0.0)  # calibrated actuator asymmetry: rest angle of each joint, rad
    asymmetry: float = 0.0  # calibrated actuator asymmetry: commands to the right (< 0) are scaled by 1 + this


@dataclass(frozen=True)
class Current:
    """A background water current: kind "uniform" (velocity (vx, vy) m/s) or "pump" (the
    circulation cell of `physics.pump_field`: peak speed m/s, sense +1 counter-clockwise)."""

    kind: str = "uniform"
    velocity: tuple = (0.0, 0.0)
    speed: float = 0.0
    sense: float = 1.0


@dataclass(frozen=True)
class Battery:
    """Battery fade: over `over_s` seconds of session the CPG's amplitudes fall by the fraction
    `amplitude_drop` and its frequency by `frequency_drop` (linearly), then stay there."""

    amplitude_drop: float = 0.2
    frequency_drop: float = 0.1
    over_s: float = 1800.0


@dataclass(frozen=True)
class Walls:
    """The tank's walls. Contact: the nose, the joints and the tail tip are points of a body of
    half width `half_width` (m); a point nearer a wall than that is pushed back by a spring
    (`stiffness`, N/m) and damper (`damping`, N s/m) normal to the wall, no friction. Near-wall
    hydrodynamics: the trailing-edge force grows by the factor 1 + thrust_gain exp(-d / fin_span)
    with d the tail tip's distance to the nearest wall (ground effect, Quinn et al. 2014)."""

    half_width: float = 0.025
    stiffness: float = 2000.0
    damping: float = 20.0
    thrust_gain: float = 0.3


@dataclass(frozen=True)
class Effects:
    """Physical effects, all off by default."""

    current: Current | None = None
    delay: float = 0.0  # command delay, s (0 <= delay < h)
    battery: Battery | None = None
    joint_bias: tuple | None = None  # extra rest angle per joint, rad
    added_drag: float | None = None  # extra drag area C_D A on the head, m^2
    walls: Walls | None = None
    tank: tuple = TANK  # m

    def on(self) -> list[str]:
        """Names of the effects that are on."""
        return [f.name for f in dataclasses.fields(self) if f.name != "tank" and getattr(self, f.name) not in (None, 0.0)]


@dataclass(frozen=True)
class FishModel:
    name: str = "koi carp"
    body: Body = field(default_factory=Body)
    servo: Servo = field(default_factory=Servo)
    cpg: cpg.CPGParams = field(default_factory=cpg.CPGParams)
    effects: Effects = field(default_factory=Effects)
    dt: float = 0.01  # integration step, s (must divide h/2 and the camera's 0.04 s)
    calibration: dict = field(default_factory=dict)
    source: str = ""

    @classmethod
    def default(cls) -> "FishModel":
        text = resources.files("koi.services.sim").joinpath("physics_fish.json").read_text()
        return cls.from_dict(json.loads(text), "embedded physics_fish.json")

    @classmethod
    def load(cls, path) -> "FishModel":
        return cls.from_dict(read_json(path, FishModelError, "fish model"), str(path))

    @classmethod
    def from_dict(cls, d: dict, where: str = "fish model") -> "FishModel":
        def fail(msg):
            raise FishModelError(f"{where}: {msg}")

        if not isinstance(d, dict):
            fail("expected a JSON object")
        if d.get("schema") != FISH_SCHEMA:
            fail(f"schema must be {FISH_SCHEMA}, got {d.get('schema')!r}")

        def block(kind, value, name):
            if value is None:
                return None
            if not isinstance(value, dict):
                fail(f"{name} must be an object")
            names = {f.name: f for f in dataclasses.fields(kind)}
            unknown = sorted(set(value) - set(names))
            if unknown:
                fail(f"{name}: unknown key(s) {', '.join(unknown)} (known: {', '.join(names)})")
            out = {}
            for k, v in value.items():
                default = getattr(kind(), k)
                if v is None and default is None:  # an optional effect, off
                    out[k] = None
                    continue
                if isinstance(default, tuple) or (k == "joint_bias"):
                    if not isinstance(v, list) or not all(isinstance(x, (int, float)) for x in v):
                        fail(f"{name}.{k} must be a list of numbers")
                    want = len(default) if isinstance(default, tuple) else 3
                    if len(v) != want:
                        fail(f"{name}.{k} must have {want} entries, got {len(v)}")
                    v = tuple(float(x) for x in v)
                elif isinstance(default, (int, float)) and not isinstance(default, bool) or k in ("delay", "added_drag"):
                    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                        fail(f"{name}.{k} must be a finite number, got {v!r}")
                    v = float(v)
                elif isinstance(default, str) and not isinstance(v, str):
                    fail(f"{name}.{k} must be a string")
                out[k] = v
            return out

        top = {"schema", "name", "body", "servo", "cpg", "effects", "dt", "calibration"}
        unknown = sorted(set(d) - top)
        if unknown:
            fail(f"unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(top))})")
        body = Body(**block(Body, d.get("body", {}), "body"))
        servo = Servo(**block(Servo, d.get("servo", {}), "servo"))
        params = cpg.CPGParams(**block(cpg.CPGParams, d.get("cpg", {}), "cpg"))
        eff = dict(block(Effects, d.get("effects", {}), "effects"))
        for key, kind in (("current", Current), ("battery", Battery), ("walls", Walls)):
            if key in eff and eff[key] is not None:
                eff[key] = kind(**block(kind, eff[key], f"effects.{key}"))
        effects = Effects(**eff)
        dt = d.get("dt", 0.01)
        if not isinstance(dt, (int, float)) or dt <= 0:
            fail(f"dt must be a positive number, got {dt!r}")
        model = cls(name=str(d.get("name", "")), body=body, servo=servo, cpg=params, effects=effects, dt=float(dt),
                    calibration=d.get("calibration", {}) or {}, source=where)
        problems = model.check()
        if problems:
            fail("; ".join(problems))
        return model

    def check(self) -> list[str]:
        """What makes this model unusable, if anything."""
        p = []
        h = self.cpg.h
        for name, v in (("length", self.body.length), ("mass", self.body.mass), ("height", self.body.height)):
            if len(v) != 4 or min(v) <= 0:
                p.append(f"body.{name} needs 4 positive entries")
        for tick, what in ((h / 2, "h/2"), (0.04, "the camera's 0.04 s")):
            if abs(round(tick / self.dt) * self.dt - tick) > 1e-9:
                p.append(f"dt {self.dt} s must divide {what}")
        e = self.effects
        if not 0 <= e.delay < h:
            p.append(f"effects.delay must be in [0, {h}) s, got {e.delay}")
        if e.current is not None and e.current.kind not in ("uniform", "pump"):
            p.append(f"effects.current.kind must be 'uniform' or 'pump', got {e.current.kind!r}")
        if e.battery is not None and not (0 <= e.battery.amplitude_drop < 1 and 0 <= e.battery.frequency_drop < 1
                                          and e.battery.over_s > 0):
            p.append("effects.battery: drops must be in [0, 1) and over_s positive")
        if e.added_drag is not None and e.added_drag < 0:
            p.append("effects.added_drag must be >= 0")
        return p

    def with_effects(self, **changes) -> "FishModel":
        """This model with some effects replaced (tests, scripts)."""
        return dataclasses.replace(self, effects=dataclasses.replace(self.effects, **changes))

    def to_dict(self) -> dict:
        def plain(obj):
            if dataclasses.is_dataclass(obj):
                return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
            if isinstance(obj, tuple):
                return [plain(x) for x in obj]
            return obj

        eff = plain(self.effects)
        eff.pop("tank")
        return {"schema": FISH_SCHEMA, "name": self.name, "body": plain(self.body), "servo": plain(self.servo),
                "cpg": plain(self.cpg), "effects": eff, "dt": self.dt, "calibration": self.calibration}
