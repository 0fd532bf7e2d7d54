"""Candidate effects as parametric corrections of the simulator, and their fit to measured steps.

Every candidate is a block of the surrogate's `effects` (`koi.services.sim.effects`): the fit runs
the very step `koi sim` and the trainer run, from each step's measured start pose under its
action, and compares it with the measured poses through the step (`data.TAUS`). Two nuisance
terms are in every model, the null one too, because they are in any lab's recordings and are no
physics the simulator left out: a lag of up to one camera frame (a tracker's filter, frame timing)
and the head's yaw with the tail beat (a mean heading and sideways offset per phase of the beat,
t_a and tau, taken out of the residuals).

Residuals are in units of the camera's accuracy (`SIGMA_POS` m, `SIGMA_YAW` rad) and fitted with a
robust loss (scipy's soft_l1), so a tracker's odd frame does not pull a fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from koi.services.guidance.curves import TANK
from koi.services.mismatch.data import TAUS, Steps
from koi.services.sim.effects import Effects, StepState, advance, turn_about
from koi.services.sim.surrogate import SurrogateModel

SIGMA_POS = 0.01  # m
SIGMA_YAW = 0.03  # rad
F_SCALE = 2.0  # soft_l1 scale, in sigmas
TR_SOLVER = "lsmr"  # the trust-region subproblem by LSMR: no SVD of the tall Jacobian each iteration
# (with 1-2 parameters scipy needs "exact": its LSMR path solves a 2-d subspace that a 1-d problem lacks)
NUISANCE_LAG_S = 0.04  # one frame at 25 Hz
WALLS = ("bottom", "top", "left", "right")
JET_WIDTH_M = 0.5
JET_FALLOFF_M = 0.15


@dataclass
class Candidate:
    """One effect's parametric family: parameter names, bounds, start, and its effects block."""

    name: str  # vocabulary name
    variant: str
    params: list
    lo: list
    hi: list
    x0: list

    @property
    def is_cell(self) -> bool:
        """The pump's circulation cell (with or without the pick-up), not a jet along one wall."""
        return self.name == "pump_current" and self.variant.startswith("cell")

    @property
    def refines(self) -> tuple | None:
        """(name, variant) of the simpler candidate this one only refines: it may be named only
        where that one passes on its own (a slip is a biased joint's, so the turn must be there)."""
        return ("actuator_bias", "") if (self.name, self.variant) == ("actuator_bias", "slip") else None

    @property
    def whole_tank_drift(self) -> bool:
        """A drift of the water over the whole tank: a uniform current or the pump's cell."""
        return self.name == "current" or self.is_cell

    def block(self, theta, ctx) -> dict:
        """{vocabulary name: effect params} for parameters theta."""
        th = list(map(float, theta))
        n = self.name
        if n == "current":
            return {n: {"vx": th[0], "vy": th[1], "pickup_s": th[2] if self.variant == "pickup" else 0.0}}
        if n == "pump_current":
            if self.is_cell:
                # the strongest flow of the cell is along the long walls; report the bottom wall's
                speed = abs(th[0])
                return {n: {"peak_speed": speed, "direction": 0.0 if th[0] >= 0 else math.pi,
                            "region": jet_region("bottom"), "falloff_m": JET_FALLOFF_M, "shape": "cell",
                            "pickup_s": th[1] if self.variant == "cell_pickup" else 0.0}}
            u, v = th
            return {n: {"peak_speed": math.hypot(u, v), "direction": math.atan2(v, u), "region": jet_region(self.variant),
                        "falloff_m": JET_FALLOFF_M, "shape": "jet", "pickup_s": 0.0}}
        if n == "actuation_delay":
            return {n: {"lag_s": th[0]}}
        if n == "yaw_inertia":
            return {n: {"carry": th[0]}}
        if n == "turn_speed_loss":
            return {n: {"loss_per_rad": th[0]}}
        if n == "speed_dependent_turning":
            return {n: {"gain": th[0]}}
        if n == "wall_effect":
            return {n: {"band_m": float(self.variant), "slowdown": th[0], "push_speed": th[1]}}
        if n == "battery_fade":
            return {n: {"fraction_lost": th[0], "t0": 0.0, "t1": ctx["t_end"],
                        "turn_share": 0.0 if self.variant == "speed" else 1.0}}
        if n == "actuator_bias":
            return {n: {"rad_per_step": th[0], "slip_rad": th[1] if self.variant == "slip" else 0.0}}
        if n == "table_misfit":
            if self.variant == "speed":
                return {n: {"speed_factor": th[0], "actions": []}}
            return {n: {"speed_factor": th[0], "actions": [{"m": m, "turn_factor": th[1 + m]} for m in range(7)]}}
        raise ValueError(n)


def jet_region(wall: str, tank=TANK, width: float = JET_WIDTH_M) -> list:
    Lx, Ly = tank
    return {"bottom": [0.0, Lx, 0.0, width], "top": [0.0, Lx, Ly - width, Ly], "left": [0.0, width, 0.0, Ly],
            "right": [Lx - width, Lx, 0.0, Ly]}[wall]


def candidates() -> list[Candidate]:
    """All candidate families (several variants for the pump and the wall; the best is kept)."""
    c = [Candidate("current", "", ["vx", "vy"], [-0.2, -0.2], [0.2, 0.2], [0.0, 0.0]),
         # a fish released at rest that the water takes seconds to speed up (effects.pickup)
         Candidate("current", "pickup", ["vx", "vy", "pickup_s"], [-0.2, -0.2, 0.0], [0.2, 0.2, 15.0], [0.0, 0.0, 2.0])]
    for w in WALLS:
        c.append(Candidate("pump_current", w, ["u", "v"], [-0.3, -0.3], [0.3, 0.3], [0.0, 0.0]))
    c.append(Candidate("pump_current", "cell", ["signed_speed"], [-0.3], [0.3], [0.0]))
    c.append(Candidate("pump_current", "cell_pickup", ["signed_speed", "pickup_s"], [-0.3, 0.0], [0.3, 15.0], [0.0, 2.0]))
    c.append(Candidate("actuation_delay", "", ["lag_s"], [0.0], [0.45], [0.1]))
    c.append(Candidate("yaw_inertia", "", ["carry"], [0.0], [0.9], [0.2]))
    c.append(Candidate("turn_speed_loss", "", ["loss_per_rad"], [0.0], [3.0], [0.2]))
    c.append(Candidate("speed_dependent_turning", "", ["gain"], [0.0], [4.0], [0.5]))
    for band in ("0.15", "0.3"):
        c.append(Candidate("wall_effect", band, ["slowdown", "push_speed"], [0.0, -0.1], [1.0, 0.1], [0.1, 0.0]))
    c.append(Candidate("battery_fade", "", ["fraction_lost"], [0.0], [0.9], [0.05]))
    # a weaker beat that keeps its turns (they come from the beat's offset, which it keeps)
    c.append(Candidate("battery_fade", "speed", ["fraction_lost"], [0.0], [0.9], [0.05]))
    c.append(Candidate("actuator_bias", "", ["rad_per_step"], [-0.3], [0.3], [0.0]))
    # a biased joint also bends the body, so the head points off the way the fish goes (after the
    # plain bias: a refinement is judged after the candidate it refines, `Candidate.refines`)
    c.append(Candidate("actuator_bias", "slip", ["rad_per_step", "slip_rad"], [-0.3, -0.3], [0.3, 0.3], [0.0, 0.0]))
    c.append(Candidate("table_misfit", "speed", ["speed_factor"], [0.3], [2.0], [1.0]))
    c.append(Candidate("table_misfit", "turns", ["speed_factor"] + [f"turn_factor_{m}" for m in range(7)],
                       [0.3] + [-1.0] * 7, [2.0] + [3.0] * 7, [1.0] * 8))
    return c


NUISANCE = Candidate("actuation_delay", "nuisance", ["lag_s"], [0.0], [NUISANCE_LAG_S], [0.02])


class Fitter:
    """Predictions and residuals of models (lists of candidates) on a set of steps."""

    def __init__(self, table: SurrogateModel, steps: Steps, t_end: float):
        self.table = table.with_effects({})
        self.steps = steps
        self.ctx = {"t_end": t_end}

    def effects_of(self, model: list, theta) -> dict:
        """The effects block of a model (candidates with their stacked parameters)."""
        out, i = {}, 0
        for c in model:
            out.update(c.block(theta[i:i + len(c.params)], self.ctx))
            i += len(c.params)
        return out

    def predict(self, effects: dict, steps: Steps | None = None):
        """Simulated poses [N, S] at the samples of each step, from its measured start."""
        effects, s = resolve(effects, steps or self.steps)
        t = self.table
        eff = Effects.from_dict(effects) if effects else Effects()
        tau_ = (TAUS[None, :] * s.dt[:, None]) / t.h
        S = tau_.shape[1]
        rep = lambda v: np.repeat(v, S)  # noqa: E731
        st = StepState(rep(s.k), rep(s.m_prev), rep(s.turn_prev), rep(s.t0))
        D = t.D if s.D is None else np.repeat(s.D, S, axis=0)
        A = t.A if s.A is None else np.repeat(s.A, S, axis=0)
        x, y, yaw, _ = advance(rep(s.x0), rep(s.y0), rep(s.yaw0), rep(s.m), st, D, A, t.ramp_base, t.h, eff,
                               tau_.ravel())
        shape = tau_.shape
        x, y = rotate(x, y, rep(s.x0), rep(s.y0), None if s.rot is None else rep(s.rot))
        x, y, yaw = x.reshape(shape), y.reshape(shape), yaw.reshape(shape)
        return add_shape(x, y, yaw, s.yaw0[:, None], s.shape)

    def raw_residuals(self, effects: dict, steps: Steps | None = None):
        """[N, S, 3] residuals (measured - predicted) in sigma units: along-track x, y and heading;
        and the body-frame sideways offset [N, S] (for the beat's template)."""
        s = steps or self.steps
        x, y, yaw = self.predict(effects, steps)
        ex, ey, eyaw = (s.X - x) / SIGMA_POS, (s.Y - y) / SIGMA_POS, (s.YAW - yaw) / SIGMA_YAW
        return np.stack([ex, ey, eyaw], axis=-1)

    @staticmethod
    def template(res, steps: Steps):
        """The beat's mean heading and sideways residual per (t_a, tau): [2, S, 2]. It is the part of
        the mean residual that a straight ramp through the step's end (tau = 1) does not explain:
        zero at the step's ends, so a turn or drift over the whole step stays in the residual."""
        lat = -res[..., 0] * np.sin(steps.yaw0)[:, None] + res[..., 1] * np.cos(steps.yaw0)[:, None]
        both = np.stack([res[..., 2], lat], axis=-1)  # [N, S, 2]
        out = np.zeros((2, res.shape[1], 2))
        for ta in (0, 1):
            w = (steps.ok & ((steps.k % 2) == ta)[:, None]).astype(np.float64)  # [N, S]
            n = w.sum(0)
            out[ta] = (both * w[..., None]).sum(0) / np.where(n > 0, n, 1.0)[:, None]
        return out - TAUS[None, :, None] / TAUS[-1] * out[:, -1:, :]

    @staticmethod
    def apply_template(res, steps: Steps, tmpl):
        ta = steps.k % 2
        r = res.copy()
        r[..., 2] -= tmpl[ta, :, 0]
        s, c = np.sin(steps.yaw0)[:, None], np.cos(steps.yaw0)[:, None]
        r[..., 0] -= -s * tmpl[ta, :, 1]
        r[..., 1] -= c * tmpl[ta, :, 1]
        return r

    def fit(self, model: list, x0=None):
        """Least-squares parameters of `model` (nuisance lag first) on these steps: (theta, template)."""
        full = [NUISANCE] + [c for c in model]
        lo = np.concatenate([c.lo for c in full])
        hi = np.concatenate([c.hi for c in full])
        start = np.clip(np.concatenate([c.x0 for c in full]) if x0 is None else x0, lo, hi)
        ok = self.steps.ok

        def fun(theta):
            eff = self.effects_of(_merge_lag(full), theta)
            res = self.raw_residuals(eff)
            res = self.apply_template(res, self.steps, self.template(res, self.steps))
            return res[ok].ravel()

        sol = least_squares(fun, start, bounds=(lo, hi), loss="soft_l1", f_scale=F_SCALE, max_nfev=60 * len(start),
                            x_scale="jac",
                            tr_solver=TR_SOLVER if len(start) > 2 else "exact")
        eff = self.effects_of(_merge_lag(full), sol.x)
        tmpl = self.template(self.raw_residuals(eff), self.steps)
        return sol.x, tmpl, _merge_lag(full)

    def step_loss(self, effects: dict, tmpl, steps: Steps):
        """Per-step robust loss (sum over its samples of soft_l1) on `steps`, with the template."""
        res = self.apply_template(self.raw_residuals(effects, steps), steps, tmpl)
        z = (res / F_SCALE) ** 2
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0) * F_SCALE ** 2
        rho = np.where(steps.ok[..., None], rho, 0.0)
        return rho.sum(axis=(1, 2))


def rotate(x, y, x0, y0, rot):
    """Positions (x, y) turned by rot (rad) about the step's start (x0, y0): the reference's chord
    direction (None: unchanged)."""
    if rot is None:
        return x, y
    return turn_about(x, y, x0, y0, np.cos(rot), np.sin(rot))


def resolve(effects: dict, steps: Steps) -> tuple[dict, Steps]:
    """The effects and steps a prediction runs: where the reference was run at several command
    delays (`Steps.lag_grid`), an `actuation_delay` is the reference's own at that lag, not the
    table step's, so it leaves the effects and picks the steps' reference at its lag."""
    if steps.lag_grid is None or "actuation_delay" not in effects:
        return effects, steps
    rest = {k: v for k, v in effects.items() if k != "actuation_delay"}
    return rest, steps.at_lag(float(effects["actuation_delay"]["lag_s"]))


def add_shape(x, y, yaw, yaw0, shape):
    """Poses with a reference's own path off its arc (`Steps.shape`, body frame of a start
    heading yaw0) added; shape None: unchanged."""
    if shape is None:
        return x, y, yaw
    c, s = np.cos(yaw0), np.sin(yaw0)
    return x + c * shape[..., 0] - s * shape[..., 1], y + s * shape[..., 0] + c * shape[..., 1], yaw + shape[..., 2]


def _merge_lag(full: list) -> list:
    """A model with a real actuation delay drops the nuisance lag (the delay covers it)."""
    if any(c.name == "actuation_delay" and c.variant != "nuisance" for c in full):
        return [c if c.variant != "nuisance" else _NOLAG for c in full]
    return full


class _NoLag(Candidate):
    def block(self, theta, ctx) -> dict:
        return {}


_NOLAG = _NoLag("none", "nuisance", ["unused"], [0.0], [NUISANCE_LAG_S], [0.0])
