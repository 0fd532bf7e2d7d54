"""The surrogate simulator of section 3.2 (Table 1, eq. 5-7), exactly as NOTES.md fixes it.

- D[m][t_a] and A[m][t_a] are the position and heading CHANGES over one step of h = 0.5 s
  (metres, radians, heading counter-clockwise positive).
- The speed ramps from rest as v(k) = (1 - b^-k) V_max (eq. 5, b = `ramp_base` = 1.15); the step
  from k to k+1 moves the arc length v(k+1)/V_max * D[m][t_a(k)] (eq. 6, so the fish moves in its
  first step) and turns A[m][t_a(k)] (turning is not scaled with speed).
- Within a step the motion is an arc: constant speed and turn rate, integrated exactly.
- t_a(k) = k mod 2. The pose (x, y) is the centre of gravity, yaw the heading.

`step` and `arc_pose` are pure and written against an array namespace (numpy or torch), over any
batch shape: the sim service steps one fish with them and the batched trainer many.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from koi.services.arrays import SCALAR, array_namespace, dtype_of

from koi.services.jsonfile import read_json

N_ACTIONS = 7
MODEL_SCHEMA = 2
SCHEMAS = (1, 2)
"""Schema 1: the table alone; schema 2 adds the optional top-level `effects` object (`effects.py`)."""


class ModelError(ValueError):
    """A surrogate table file that cannot be used; the text names the file and the problem."""


@dataclass(frozen=True, eq=False)
class SurrogateModel:
    """A surrogate table: inputs X^m, per-step arc lengths D and heading changes A, the ramp.

    X: [7] rad, D: [7, 2] m per step, A: [7, 2] rad per step, indexed [m, t_a] with m = 0..6
    (the paper's m - 1). h: step in seconds. V_max: m/s (reported; the step uses only the ratio
    v/V_max of eq. 6). ramp_base: b of eq. 5.
    """

    X: np.ndarray
    D: np.ndarray
    A: np.ndarray
    h: float = 0.5
    V_max: float = 0.3
    ramp_base: float = 1.15
    source: str = ""
    extra: dict = field(default_factory=dict)
    effects: "Effects" = field(default_factory=lambda: _effects().Effects())

    @classmethod
    def default(cls) -> "SurrogateModel":
        """The shipped default: the paper's Table 1."""
        text = resources.files("koi.services.sim").joinpath("surrogate.json").read_text()
        return cls.from_dict(json.loads(text), "embedded surrogate.json")

    @classmethod
    def load(cls, path: str | Path) -> "SurrogateModel":
        """Read a surrogate.json file; raises ModelError naming the problem."""
        return cls.from_dict(read_json(path, ModelError, "surrogate table"), str(path))

    @classmethod
    def from_dict(cls, body: dict, where: str = "surrogate table") -> "SurrogateModel":
        def fail(msg: str):
            raise ModelError(f"{where}: {msg}")

        if not isinstance(body, dict):
            fail("expected a JSON object")
        if body.get("schema") not in SCHEMAS or isinstance(body.get("schema"), bool):
            fail(f"schema must be 1 or 2, got {body.get('schema')!r}")
        if "effects" in body and body["schema"] < 2:
            fail("an effects block needs schema 2")
        mod = _effects()
        try:
            effects = mod.Effects.from_dict(body.get("effects"), "effects")
        except mod.EffectsError as e:
            fail(str(e))
        for key in ("h", "V_max", "ramp_base"):
            v = body.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                fail(f"{key} must be a positive number, got {v!r}")
        if body["ramp_base"] <= 1:
            fail(f"ramp_base must be > 1, got {body['ramp_base']}")
        actions = body.get("actions")
        if not isinstance(actions, list) or len(actions) != N_ACTIONS:
            fail(f"actions must be a list of {N_ACTIONS} entries")
        X = np.zeros(N_ACTIONS)
        D = np.zeros((N_ACTIONS, 2))
        A = np.zeros((N_ACTIONS, 2))
        seen = set()
        for i, a in enumerate(actions):
            if not isinstance(a, dict):
                fail(f"actions[{i}] must be an object")
            m = a.get("m")
            if isinstance(m, bool) or not isinstance(m, int) or not 0 <= m < N_ACTIONS or m in seen:
                fail(f"actions[{i}].m must be a distinct integer in 0..6, got {m!r}")
            seen.add(m)
            for key, shape in (("X", None), ("D", 2), ("A", 2)):
                v = a.get(key)
                vals = [v] if shape is None else v
                if not isinstance(vals, list) or len(vals) != (shape or 1) or not all(
                    isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in vals
                ):
                    fail(f"actions[{i}].{key} must be {'a number' if shape is None else 'a list of 2 numbers [t_a=0, t_a=1]'}")
            if min(a["D"]) < 0:
                fail(f"actions[{i}].D must be >= 0 (the fish does not swim backwards)")
            X[m], D[m], A[m] = a["X"], a["D"], a["A"]
        return cls(X, D, A, float(body["h"]), float(body["V_max"]), float(body["ramp_base"]),
                   str(body.get("source", "")), {k: v for k, v in body.items() if k not in _KNOWN}, effects)

    def to_dict(self) -> dict:
        """The surrogate.json form of this table."""
        body = {
            "schema": MODEL_SCHEMA if self.effects else 1,
            "source": self.source,
            "h": self.h,
            "V_max": self.V_max,
            "ramp_base": self.ramp_base,
            "actions": [
                {"m": m, "X": float(self.X[m]), "D": [float(v) for v in self.D[m]], "A": [float(v) for v in self.A[m]]}
                for m in range(N_ACTIONS)
            ],
            **self.extra,
        }
        if self.effects:
            body["effects"] = self.effects.to_dict()
        return body

    def with_effects(self, effects) -> "SurrogateModel":
        """This table with another effects block (an `Effects` or its dict form)."""
        import dataclasses

        mod = _effects()
        if not isinstance(effects, mod.Effects):
            effects = mod.Effects.from_dict(effects)
        return dataclasses.replace(self, effects=effects)


_KNOWN = {"schema", "source", "h", "V_max", "ramp_base", "actions", "effects"}


def _effects():
    """koi.services.sim.effects, imported late (it builds on this module's step)."""
    from koi.services.sim import effects

    return effects




def speed(k, V_max: float, ramp_base: float):
    """Eq. 5: v(k) = (1 - ramp_base^-k) V_max, m/s (k counted from the start of the run)."""
    xp = array_namespace(k)
    return ramp_factor(xp.astype(k, xp.float64) - 1.0, ramp_base, xp.float64) * V_max


def ramp_factor(k, ramp_base: float, dtype):
    """Eq. 5's share of full speed in step k (k = 0 the run's first step): 1 - b^-(k+1), b =
    ramp_base > 1, for step indices k (an array of any namespace, or one number) in `dtype`.

    Computed as 1 - exp(-(k+1) ln b), the same number to a few ulps: a compiled kernel's exp costs
    a fraction of its pow (the compiled line environment stepped 1.055 and 1.069 x faster at 65,536
    fish in two A/Bs in one process)."""
    xp = array_namespace(k)
    return 1.0 - xp.exp((xp.astype(k, dtype) + 1.0) * -math.log(ramp_base))


def _sinc(z, xp):
    """sin(z)/z, safe at 0."""
    small = xp.abs(z) < 1e-6
    z_safe = xp.where(small, xp.ones_like(z), z)
    return xp.where(small, 1.0 - z * z / 6.0, xp.sin(z_safe) / z_safe)


def arc_pose(x, y, yaw, s, dyaw, tau):
    """The pose a fraction tau in [0, 1] along an arc of length s (m) that turns dyaw (rad),
    starting at (x, y, yaw). Exact for constant speed and turn rate."""
    xp = array_namespace(x)
    ds, dth = s * tau, dyaw * tau
    chord = ds * _sinc(dth / 2.0, xp)
    mid = yaw + dth / 2.0
    return x + chord * xp.cos(mid), y + chord * xp.sin(mid), yaw + dth


def step_increments(k, m, D, A, ramp_base: float):
    """Arc length (m) and heading change (rad) of the step from pose k to pose k+1 under action m.

    k, m: integer arrays [N] (or any shape, with shared tables); D, A: [7, 2] tables shared by all
    fish, or [N, 7, 2] with one table per fish (domain randomisation), in the same namespace.
    """
    xp = array_namespace(k, m)  # SCALAR for one fish's plain ints (D, A numpy [7, 2] then)
    idx = m * 2 + k % 2
    if xp is SCALAR:
        D_km, A_km = float(D[m, k % 2]), float(A[m, k % 2])
    elif D.ndim == 3:
        n = D.shape[0]
        D_km = xp.take_along_axis(xp.reshape(D, (n, -1)), idx[:, None], axis=1)[:, 0]
        A_km = xp.take_along_axis(xp.reshape(A, (n, -1)), idx[:, None], axis=1)[:, 0]
    else:
        D_km = xp.reshape(xp.take(xp.reshape(D, (-1,)), xp.reshape(idx, (-1,))), idx.shape)
        A_km = xp.reshape(xp.take(xp.reshape(A, (-1,)), xp.reshape(idx, (-1,))), idx.shape)
    return ramp_factor(k, ramp_base, dtype_of(D_km)) * D_km, A_km


def step(x, y, yaw, k, m, D, A, ramp_base: float):
    """Eq. 6-7: the pose k+1 reached from pose k = (x, y, yaw) under action index m (0..6).

    Returns (x, y, yaw) at the start of step k+1; yaw is not wrapped (unwrap with `wrap_angle`)."""
    s, dyaw = step_increments(k, m, D, A, ramp_base)
    return arc_pose(x, y, yaw, s, dyaw, 1.0)

