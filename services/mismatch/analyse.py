"""The analysis behind `koi mismatch`: choose, on held-out runs, which effects the recordings show.

Method:
1. Split the runs (never samples) into three folds by their place in time order (j mod 3): each
   fold's runs are held out from a fit on the other two. Fold 2 (every third run, at least 2) is
   `fit`'s held-out set. With fewer than 4 runs there is no held-out set: the choice is made
   in-sample with a BIC penalty and `fit` is null with the reason.
2. Null model: the simulator as given plus the nuisance terms of `model.py` (a lag of up to one
   frame, the beat's heading template), fitted on the training runs.
3. Forward selection: every candidate effect not yet in the model is fitted on each fold's
   training runs together with the chosen ones; its evidence is the reduction of the robust loss on
   the held-out steps of all folds (every run is held out once), as a z statistic over the held-out
   steps (clusters of BLOCK_STEPS consecutive steps of a run). The strongest candidate that passes
   the explicit null (z >= Z_MIN and a share of the held-out loss >= SHARE_MIN, SHARE_DRIFT for a
   drift of the water over the whole tank, SHARE_FADE for a battery's fade; or for an effect of one
   part of the tank (LOCAL_EFFECTS) z >= Z_MIN_LARGE and a share >= SHARE_LARGE, both per effect;
   and a size a lab would care about, `MIN_SIZE`) joins; repeat until none passes. Confusable
   effects compete in the same round, so the one whose shape fits (within the step or across steps,
   in the tank frame or the body frame, a trend over time or a constant) wins and the other
   explains nothing after it. No effect passing is the answer "nothing significant is missing".
   A candidate with z < SCREEN_Z in one round is not fitted again in the next (speed).
4. The chosen effects are refitted on all runs for corrected.json; `fit` reports the training fit
   on the held-out runs against the simulator as given (one step, and open-loop rollouts).
5. What is left in the residuals (by tank region, action, time, previous step) is described by
   shape in `unexplained` when it is large and significant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from koi.services.mismatch.data import RunData, Steps, steps_of
from koi.services.mismatch.model import NUISANCE, SIGMA_POS, SIGMA_YAW, Candidate, Fitter, add_shape, candidates, resolve, rotate
from koi.services.angles import wrap_angle
from koi.services.guidance.curves import TANK
from koi.services.sim.effects import Effects, StepState, advance
from koi.services.sim.surrogate import SurrogateModel

import os

DEBUG = bool(os.environ.get("KOI_MISMATCH_DEBUG"))
Z_MIN = 4.0
SHARE_MIN = 0.03
MIN_SIZE = {
    "current": 0.005,  # m/s
    "pump_current": 0.01,  # m/s
    "actuation_delay": 0.06,  # s (beyond one frame of lag)
    "yaw_inertia": 0.1,
    "turn_speed_loss": 0.15,  # per rad
    "speed_dependent_turning": 0.3,
    "wall_effect": 0.1,  # slowdown, or push in m/s * 10
    # fraction of the forward speed lost over the session. A fade's fit on the physics fish reads
    # low: half-magnitude fades (the beat's amplitude down 0.2-0.3, 4.5-7 % of the speed lost) were
    # fitted at 0.040-0.070 on tuning seeds 0-11 (z 5.5-8.8, shares 7-15 %): a bar of 5 % missed one
    # and passed five by under 0.01. Effect-free sessions fitted at most 0.014 (surrogate, z <= 3) and 0.007
    # (physics); the largest fade beside another effect with z >= 4 and a 1 % share, 0.028 (a
    # surrogate current session), is under this bar.
    "battery_fade": 0.035,
    "actuator_bias": 0.006,  # rad per step
    "table_misfit": 0.04,  # |speed_factor - 1|, or a turn changed by 0.02 rad per step
}
SHARE_DRIFT = 0.01
"""The general bar's share for a drift of the water over the whole tank (`current`, the pump's
`cell`): nothing else in the model moves the fish in the tank frame alone, so its z is the
evidence, and on physics-fish sessions its share is small however clear it is (the replay's own
spread is in the null loss): a half-magnitude uniform current of 1.0-1.4 cm/s gave z 8-10 with a
share of 2.2-3.3 % (tuning seeds 0-3), a pump's cell z 5-7 at 1.1-1.9 % (seeds 0-1), where
effect-free sessions gave both z <= 0.3; seeds 0-9 (surrogate) and 0-5 (physics), every cell,
then showed no false alarm at this bar."""
SHARE_FADE = 0.01
"""The general bar's share for battery_fade: like a drift of the water it acts on every step (a
trend over the session that nothing else in the model has), so its z is the evidence, and on
physics-fish sessions the replay's own spread in the null loss keeps its share small: half-magnitude
fades (the beat's amplitude down 0.2-0.3 over 360 s, 6-7 % of the speed lost) gave z 5.9-8.5 with
shares of 2.0-3.1 %, full ones 5-10 %; effect-free sessions z <= 1.5 at a share of 0.0 % (tuning
seeds 0-5)."""
Z_MIN_LARGE = {"wall_effect": 2.0, "pump_current": 2.5}
SHARE_LARGE = {"wall_effect": 0.005, "pump_current": 0.10}
LOCAL_EFFECTS = tuple(SHARE_LARGE)
"""A second bar for the effects that act in one part of the tank only (few steps see them, so
their z is small however strong they are): z >= Z_MIN_LARGE with at least SHARE_LARGE of the
held-out loss. The share is what keeps effect-free sessions out. wall_effect: on the tuning
seeds' effect-free sessions (0-59) its share was at most 0.1 % (its z up to 2.5); its z bar is 2.0
because on seeds 20-59 one full-magnitude wall session had z 2.28 with a share of 15 % (all the
others 2.8 and more). On half-magnitude wall sessions its share was 0.8-8 %: a bar of 10 % named
4 of seeds 0-19, 1 % 16 of those and 38 of seeds 20-59 (the two it missed had 0.84 and 0.89 % at
z 3.1 and 3.2), 0.5 % names those two as well (seeds 20-39 at 0.5 %: 20 of 20, no other names).
pump_current keeps 10 %: a lower bar let a small jet join a uniform current on physics-fish
sessions (share 1.2 %), and its half-magnitude sessions pass 10 % already."""
SCREEN_Z = 1.0
"""A candidate whose z was below this in one round is not fitted again in the next (speed: an
effect that explained nothing beside the chosen ones does not start to after one more joins)."""
BLOCK_STEPS = 1
"""Held-out steps are clustered in blocks of this many consecutive steps of a run for the z. One:
steps share only their boundary pose, whose camera noise makes neighbouring steps' errors
anti-correlated (so per-step z errs on the safe side under the null); longer blocks (2 and 4
were tried) cost the effects seen in few places (near a wall) most of their evidence."""
TURN_MISFIT_RAD = 0.02
"""A table action is named in table_misfit when its turn changes by at least this (rad per step)."""
ROLLOUT_STEPS = {"rollout_5s": 10, "rollout_10s": 20}


@dataclass
class Chosen:
    cand: Candidate
    z: float
    p: float
    share: float  # of the null's held-out loss, at the round it joined


def share_min(c: Candidate) -> float:
    """The general bar's least share of the held-out loss for candidate c."""
    if c.whole_tank_drift:
        return SHARE_DRIFT
    if c.name == "battery_fade":
        return SHARE_FADE
    return SHARE_MIN


def size_of(c: Candidate, block: dict, table: SurrogateModel) -> float:
    """How big an effect is, in the units MIN_SIZE uses."""
    p = block[c.name]
    n = c.name
    if n == "current":
        return math.hypot(p["vx"], p["vy"])
    if n == "pump_current":
        return p["peak_speed"]
    if n == "actuation_delay":
        return p["lag_s"]
    if n == "yaw_inertia":
        return p["carry"]
    if n == "turn_speed_loss":
        return p["loss_per_rad"]
    if n == "speed_dependent_turning":
        return p["gain"]
    if n == "wall_effect":
        return max(p["slowdown"], 10 * abs(p["push_speed"]))
    if n == "battery_fade":
        return p["fraction_lost"]
    if n == "actuator_bias":
        return abs(p["rad_per_step"])
    if n == "table_misfit":
        turn = max((turn_change(a, table) for a in p["actions"]), default=0.0)
        return max(abs(p["speed_factor"] - 1), turn / TURN_MISFIT_RAD * MIN_SIZE["table_misfit"])
    return 0.0


def prune(block: dict, table: SurrogateModel) -> dict:
    """Drop parts of an effect too small to name (table actions whose turn hardly changes)."""
    out = {k: dict(v) for k, v in block.items()}
    tm = out.get("table_misfit")
    if tm is not None:
        tm["actions"] = [a for a in tm["actions"] if turn_change(a, table) >= TURN_MISFIT_RAD]
    return out


def turn_change(action: dict, table: SurrogateModel) -> float:
    """How much a table_misfit turn factor changes its action's turn, rad per step (mean over t_a)."""
    return abs(action["turn_factor"] - 1) * float(np.abs(table.A[action["m"]]).mean())


def clustered_z(d: np.ndarray, groups: np.ndarray) -> float:
    """z of mean(d) > 0 with a cluster-robust standard error (clusters = runs)."""
    n = len(d)
    if n < 2:
        return 0.0
    mean = d.mean()
    sums = np.bincount(groups, weights=d - mean)
    se = math.sqrt(float((sums ** 2).sum())) / n
    return float(mean / se) if se > 0 else (math.inf if mean > 0 else 0.0)


class Analysis:
    """The runs, their steps and the folds: fold j holds out the runs whose place in time order is
    j mod 3; fold 2's held-out runs are `fit`'s held-out set."""

    def __init__(self, runs: list[RunData], table: SurrogateModel, reference=None):
        """reference: a FishModel to replay every run on (`reference.py`) as the simulator, instead
        of the table's entries."""
        self.runs = runs
        self.table = table.with_effects({})
        self.steps = steps_of(runs, table.h)
        if reference is not None:
            from koi.services.mismatch.reference import reference_steps

            self.steps = reference_steps(self.steps, self.table, reference)
        order = sorted(range(len(runs)), key=lambda i: (runs[i].session, runs[i].t[0]))
        self.n_runs = len(runs)
        self.fold_of = np.zeros(len(runs), dtype=np.int64)
        for j, i in enumerate(order):
            self.fold_of[i] = j % 3
        self.cv = self.n_runs >= 4
        self.held = (self.fold_of == 2) if self.cv else np.zeros(len(runs), dtype=bool)
        self.t_end = float(self.steps.t0.max() + table.h)
        fold = self.fold_of[self.steps.run]
        if self.cv:
            self.folds = [(Fitter(self.table, self.steps.take(fold != j), self.t_end), self.steps.take(fold == j))
                          for j in range(3)]
        else:
            self.folds = [(Fitter(self.table, self.steps, self.t_end), self.steps)]
        self.fit_train, self.test = self.folds[-1] if self.cv else (self.folds[0][0], None)

    # --- selection ------------------------------------------------------------------------------
    def _cv(self, model: list, starts):
        """Fit `model` on every fold's training runs; the held-out per-step losses (all folds
        together, in fold order) and each fold's (theta, template, full model)."""
        losses, fits = [], []
        for (f, test), x0 in zip(self.folds, starts):
            th, tm, fl = f.fit(model, x0)
            losses.append(f.step_loss(f.effects_of(fl, th), tm, test))
            fits.append((th, tm, fl))
        return np.concatenate(losses), fits

    def _blocks(self) -> np.ndarray:
        """The cluster of every held-out step (in `_cv`'s order): BLOCK_STEPS consecutive steps of a run."""
        return np.concatenate([t.run * 10000 + t.k // BLOCK_STEPS for _, t in self.folds])

    def select(self, max_effects: int = 4) -> dict:
        base_loss, fits = self._cv([], [None] * len(self.folds))
        groups = np.unique(self._blocks(), return_inverse=True)[1]
        chosen: list[Chosen] = []
        model: list[Candidate] = []
        cur_loss, cur_fits = base_loss, fits
        n_target = len(base_loss)
        self.log = []
        key = lambda c: (c.name, c.variant)  # noqa: E731
        last: dict = {}
        for rnd in range(max_effects):
            passing = []
            seen: dict = {}
            for cand in candidates():
                if any(c.name == cand.name for c in model):
                    continue
                if rnd > 0 and key(cand) in last and last[key(cand)] < SCREEN_Z:
                    continue  # explained nothing in the last round: not tried again
                starts = [np.concatenate([th, cand.x0]) for th, _, _ in cur_fits]
                loss, fits = self._cv(model + [cand], starts)
                d = cur_loss - loss
                if self.cv:
                    z = clustered_z(d, groups)
                else:  # in-sample: a BIC-penalised likelihood ratio, expressed as a z
                    gain = 2 * d.sum() - len(cand.params) * math.log(max(n_target, 2))
                    z = math.copysign(math.sqrt(abs(gain)), gain)
                share = float(d.sum() / max(base_loss.sum(), 1e-12))
                th, _, fl = fits[-1]
                block = fl[-1].block(th[-len(cand.params):], self.fit_train.ctx)
                size = size_of(cand, prune(block, self.table), self.table)
                if DEBUG:
                    print(f"  {cand.name}/{cand.variant}: z {z:.1f} share {share:.3f} size {size:.3f}")
                local = cand.name in LOCAL_EFFECTS and z >= Z_MIN_LARGE[cand.name] and share >= SHARE_LARGE[cand.name]
                passes = ((z >= Z_MIN and share >= share_min(cand)) or local) and size >= MIN_SIZE[cand.name]
                if cand.refines is not None:  # candidates() lists it after the one it refines
                    passes = passes and any(key(r["cand"]) == cand.refines for r in passing)
                seen[key(cand)] = z
                self.log.append({"round": rnd + 1, "name": cand.name, "variant": cand.variant or None, "z": round(z, 3),
                                 "share": round(share, 4), "size": round(size, 4), "passes": bool(passes),
                                 "chosen": False})
                if passes:
                    passing.append({"cand": cand, "fits": fits, "loss": loss, "z": z, "share": share})
            best = self._parsimonious(passing, groups)
            last = seen
            if best is None:
                break
            for e in self.log:
                if e["round"] == rnd + 1 and e["name"] == best["cand"].name and e["variant"] == (best["cand"].variant or None):
                    e["chosen"] = True
            model.append(best["cand"])
            cur_fits, cur_loss = best["fits"], best["loss"]
            chosen.append(Chosen(best["cand"], best["z"], float(norm.sf(best["z"])), best["share"]))
        self.model, self.chosen = model, chosen
        self.theta_train = cur_fits[-1][0]
        return {"chosen": chosen}

    def _parsimonious(self, passing: list, groups) -> dict | None:
        """The candidate to add: the one with the lowest held-out loss, unless one with fewer
        parameters is not significantly worse (its loss minus the best's, z < Z_MIN): then the
        simplest such one (several table entries must not stand in for one physical effect)."""
        if not passing:
            return None
        best = min(passing, key=lambda r: r["loss"].sum())
        simpler = [r for r in passing if len(r["cand"].params) < len(best["cand"].params)]
        ok = [r for r in simpler if (clustered_z(r["loss"] - best["loss"], groups) if self.cv else 0.0) < Z_MIN]
        if ok:
            return min(ok, key=lambda r: (len(r["cand"].params), r["loss"].sum()))
        return best

    # --- corrected model ------------------------------------------------------------------------
    def corrected_effects(self) -> dict:
        """The chosen effects refitted on all runs (nuisance terms dropped), pruned."""
        if not self.model:
            self.effects_all, self.effects_train = {}, {}
            return {}
        f_all = Fitter(self.table, self.steps, self.t_end)
        th, _, full = f_all.fit(self.model, self.theta_train)
        self.effects_all = prune(_strip_nuisance(f_all.effects_of(full, th), self.model), self.table)
        eff_tr = self.fit_train.effects_of(_full(self.model), self.theta_train)
        self.effects_train = prune(_strip_nuisance(eff_tr, self.model), self.table)
        return self.effects_all

    def shares(self) -> dict[str, float]:
        """Each chosen effect's share of the null's held-out squared residual that it explains
        (the final model with and without it)."""
        target = self.test if self.test is not None else self.steps
        base = _ss(self.table, {}, target)  # the simulator as given
        full = _ss(self.table, self.effects_train, target)
        out = {}
        for c in self.model:
            without = {k: v for k, v in self.effects_train.items() if k != c.name}
            out[c.name] = float(max(0.0, (_ss(self.table, without, target) - full) / max(base, 1e-12)))
        return out

    # --- fit before / after ---------------------------------------------------------------------
    def fit_report(self) -> dict | None:
        if self.test is None:
            return None
        s = self.test
        out = {"held_out_runs": int(self.held.sum()), "one_step": {}}
        for label, eff in (("before", {}), ("after", self.effects_train)):
            x, y, yaw, _ = _predict_end(self.table, eff, s)
            ok = s.ok[:, -1]
            pos = np.hypot(s.X[ok, -1] - x[ok], s.Y[ok, -1] - y[ok])
            hd = np.abs(wrap_angle(s.YAW[ok, -1] - yaw[ok]))
            out["one_step"][label] = _stats(pos, hd)
        held_runs = [i for i in range(self.n_runs) if self.held[i]]
        for name, K in ROLLOUT_STEPS.items():
            res = {}
            for label, eff in (("before", {}), ("after", self.effects_train)):
                pos, hd = [], []
                for ri in held_runs:
                    r = rollout(self.table, eff, self.steps, ri, K)
                    if r is not None:
                        pos.append(r[0])
                        hd.append(r[1])
                res[label] = _stats(np.array(pos), np.array(hd)) if pos else None
            res["runs"] = len(pos)
            out[name] = res
        return out


def _full(model):
    from koi.services.mismatch.model import _merge_lag

    return _merge_lag([NUISANCE] + list(model))


def _strip_nuisance(eff: dict, model: list) -> dict:
    names = {c.name for c in model}
    return {k: v for k, v in eff.items() if k in names}


def _predict_end(table, eff: dict, s: Steps):
    """The simulated pose at each step's end (and its turn), from its measured start."""
    eff, s = resolve(eff, s)
    st = StepState(s.k, s.m_prev, s.turn_prev, s.t0)
    x, y, yaw, turn = advance(s.x0, s.y0, s.yaw0, s.m, st, table.D if s.D is None else s.D,
                              table.A if s.A is None else s.A, table.ramp_base, table.h,
                              Effects.from_dict(eff) if eff else Effects(), s.dt / table.h)
    x, y = rotate(x, y, s.x0, s.y0, s.rot)
    x, y, yaw = add_shape(x, y, yaw, s.yaw0, None if s.shape is None else s.shape[:, -1])
    return x, y, yaw, turn


def _ss(table, eff: dict, s: Steps) -> float:
    x, y, yaw, _ = _predict_end(table, eff, s)
    ok = s.ok[:, -1]
    e = ((s.X[ok, -1] - x[ok]) / SIGMA_POS) ** 2 + ((s.Y[ok, -1] - y[ok]) / SIGMA_POS) ** 2 \
        + (wrap_angle(s.YAW[ok, -1] - yaw[ok]) / SIGMA_YAW) ** 2
    return float(e.sum())


def _stats(pos, hd) -> dict:
    return {"position_m": {"median": float(np.median(pos)), "p95": float(np.percentile(pos, 95))},
            "heading_rad": {"median": float(np.median(hd)), "p95": float(np.percentile(hd, 95))}}


def rollout(table, eff: dict, steps: Steps, run: int, K: int, with_path: bool = False):
    """Open loop from run `run`'s first measured step under its recorded actions for K steps: the
    position (m) and heading (rad) error at step K, or None if the run has no K consecutive steps
    from its start. with_path: also the predicted and measured boundary poses [K+1, 3] each."""
    idx = np.flatnonzero(steps.run == run)
    if len(idx) < K:
        return None
    idx = idx[np.argsort(steps.k[idx])]
    k = steps.k[idx]
    if not np.all(np.diff(k[:K]) == 1) or not steps.ok[idx[K - 1], -1]:
        return None
    eff, steps = resolve(eff, steps)
    e = Effects.from_dict(eff) if eff else Effects()
    i0 = idx[0]
    x, y, yaw = np.array([steps.x0[i0]]), np.array([steps.y0[i0]]), np.array([steps.yaw0[i0]])
    m_prev, turn_prev = np.array([steps.m_prev[i0]]), np.array([0.0])
    pred = [(x[0], y[0], yaw[0])]
    meas = [(steps.x0[i0], steps.y0[i0], steps.yaw0[i0])]
    for j in range(K):
        i = idx[j]
        st = StepState(np.array([steps.k[i]]), m_prev, turn_prev, np.array([steps.t0[i]]))
        D = table.D if steps.D is None else steps.D[i:i + 1]
        A = table.A if steps.A is None else steps.A[i:i + 1]
        yaw_start = yaw
        x1, y1, yaw, turn = advance(x, y, yaw, np.array([steps.m[i]]), st, D, A, table.ramp_base, table.h, e,
                                    steps.dt[i] / table.h)
        x1, y1 = rotate(x1, y1, x, y, None if steps.rot is None else steps.rot[i:i + 1])
        x, y, yaw = add_shape(x1, y1, yaw, yaw_start, None if steps.shape is None else steps.shape[i:i + 1, -1])
        m_prev, turn_prev = np.array([steps.m[i]]), turn
        pred.append((x[0], y[0], yaw[0]))
        meas.append((steps.X[i, -1], steps.Y[i, -1], steps.YAW[i, -1]))
    i = idx[K - 1]
    pos = float(math.hypot(steps.X[i, -1] - x[0], steps.Y[i, -1] - y[0]))
    hd = float(abs(wrap_angle(np.float64(steps.YAW[i, -1] - yaw[0]))))
    if with_path:
        return pos, hd, np.array(pred), np.array(meas)
    return pos, hd


def residual_table(table, eff: dict, s: Steps) -> dict:
    """End-of-step residuals of a model on steps: world-frame position (m) and heading (rad)."""
    x, y, yaw, _ = _predict_end(table, eff, s)
    ok = s.ok[:, -1]
    return {"ok": ok, "ex": s.X[:, -1] - x, "ey": s.Y[:, -1] - y, "eyaw": wrap_angle(s.YAW[:, -1] - yaw),
            "t": s.t0, "x": s.x0, "y": s.y0, "m": s.m, "m_prev": s.m_prev, "run": s.run}


def unexplained(table, eff: dict, s: Steps, z_min: float = 5.0) -> list[dict]:
    """Structure left in the final model's residuals, described by its shape."""
    r = residual_table(table, eff, s)
    ok = r["ok"]
    if ok.sum() < 30:
        return []
    ex, ey, eyaw = r["ex"][ok], r["ey"][ok], r["eyaw"][ok]
    total = float(((ex / SIGMA_POS) ** 2 + (ey / SIGMA_POS) ** 2 + (eyaw / SIGMA_YAW) ** 2).sum())
    out = []

    def share_of(pred_x, pred_y, pred_yaw):
        ss = ((ex - pred_x) / SIGMA_POS) ** 2 + ((ey - pred_y) / SIGMA_POS) ** 2 + ((eyaw - pred_yaw) / SIGMA_YAW) ** 2
        return float(max(0.0, 1 - ss.sum() / max(total, 1e-12)))

    # by tank region: a mean drift per 0.5 m cell
    gx = np.clip((r["x"][ok] / 0.5).astype(int), 0, int(TANK[0] / 0.5) - 1)
    gy = np.clip((r["y"][ok] / 0.5).astype(int), 0, int(TANK[1] / 0.5) - 1)
    cell = gx * 10 + gy
    px, py = np.zeros_like(ex), np.zeros_like(ey)
    flagged = []
    for c in np.unique(cell):
        sel = cell == c
        if sel.sum() < 15:
            continue
        mx, my = ex[sel].mean(), ey[sel].mean()
        se = math.sqrt((ex[sel].var() + ey[sel].var()) / sel.sum())
        if math.hypot(mx, my) / max(se, 1e-9) >= z_min and math.hypot(mx, my) >= 0.005:
            px[sel], py[sel] = mx, my
            flagged.append((int(c // 10), int(c % 10), mx, my))
    if flagged:
        xs = [f[0] * 0.5 for f in flagged]
        ys = [f[1] * 0.5 for f in flagged]
        biggest = max(flagged, key=lambda f: math.hypot(f[2], f[3]))
        out.append({"shape": f"a position drift of up to {100 * math.hypot(biggest[2], biggest[3]):.1f} cm per step towards "
                             f"{math.degrees(math.atan2(biggest[3], biggest[2])):.0f} deg over part of the tank, "
                             "fitting no effect's field",
                    "where": {"region": [min(xs), max(xs) + 0.5, min(ys), max(ys) + 0.5]},
                    "explained_share": share_of(px, py, 0.0)})
    # by action: a heading residual that depends on the action
    m = r["m"][ok]
    pyaw = np.zeros_like(eyaw)
    acts = []
    for a in range(7):
        sel = m == a
        if sel.sum() < 15:
            continue
        mu, se = eyaw[sel].mean(), eyaw[sel].std() / math.sqrt(sel.sum())
        if abs(mu) / max(se, 1e-9) >= z_min and abs(mu) >= 0.02:
            pyaw[sel] = mu
            acts.append(a)
    if acts:
        out.append({"shape": "the heading change per step differs from the table's for some actions",
                    "where": {"actions": acts}, "explained_share": share_of(0.0, 0.0, pyaw)})
    # by the previous step: heading residual against the previous action's turn
    mp = r["m_prev"][ok]
    have = mp >= 0
    if have.sum() >= 30:
        a_prev = table.A[mp[have], 0]
        c = np.corrcoef(a_prev, eyaw[have])[0, 1] if np.std(a_prev) > 0 and np.std(eyaw[have]) > 0 else 0.0
        z = abs(c) * math.sqrt(have.sum())
        if z >= z_min and abs(c) >= 0.2:
            slope = np.polyfit(a_prev, eyaw[have], 1)[0]
            pred = np.zeros_like(eyaw)
            pred[have] = slope * (a_prev - a_prev.mean())
            out.append({"shape": f"the previous step's command carries into this step's heading ({slope:+.2f} rad per rad)",
                        "where": {"lag_s": float(table.h)}, "explained_share": share_of(0.0, 0.0, pred)})
    # over time: a trend in the along-track residual
    t = r["t"][ok]
    yaw0 = s.yaw0[ok]
    along = ex * np.cos(yaw0) + ey * np.sin(yaw0)
    if np.std(t) > 0:
        c = np.corrcoef(t, along)[0, 1]
        if abs(c) * math.sqrt(len(t)) >= z_min and abs(c) >= 0.2:
            slope, icpt = np.polyfit(t, along, 1)
            pred = slope * t + icpt
            out.append({"shape": f"the distance per step drifts over the session ({100 * slope * 60:+.2f} cm per step per minute)",
                        "where": {"time": [float(t.min()), float(t.max())]},
                        "explained_share": share_of(pred * np.cos(yaw0), pred * np.sin(yaw0), 0.0)})
    return [u for u in out if u["explained_share"] >= 0.02]

