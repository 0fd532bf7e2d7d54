"""Fitting a surrogate table to runs of a fish (section 3.2), by the rule NOTES.md fixes.

It works from poses at step boundaries and the actions taken, nothing else, so the same code fits
a surrogate to a simulator, to a recording of the real tank, or to any client's data:

- each step's heading change A_k = wrap(yaw_{k+1} - yaw_k) and arc length
  arc_k = c_k (A_k/2) / sin(A_k/2), c_k the chord between the two positions;
- D~[m][t_a] and the ramp base b jointly by least squares of arc_k = (1 - b^-(k+1)) D~[m][t_a]
  (for a fixed b the D~ are linear; b is found by a bounded scalar search);
- A[m][t_a] the mean heading change of the steps with that input and time tag;
- V_max = mean of all D~ entries / h (the project's rule); the paper's rule, the mean over the
  random-input runs of their largest measured speed |p_{k+1} - p_k| / h, is reported beside it.

On the surrogate itself the rule is exact: a round trip recovers its table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import N_ACTIONS, SurrogateModel, ramp_factor


@dataclass
class Run:
    """One run from rest: poses [K+1, 3] (x, y, yaw at the starts of steps 0..K) and actions [K] (m)."""

    poses: np.ndarray
    actions: np.ndarray
    kind: str = ""  # "constant" or "random" (the paper's two experiments), or "" (recorded)


@dataclass
class Fit:
    model: SurrogateModel
    counts: np.ndarray  # [7, 2] steps behind each entry
    V_max_paper: float | None  # the paper's rule (None without random runs)
    residual: float  # rms of arc_k - (1 - b^-(k+1)) D~, m
    observed: np.ndarray  # [7, 2] bool


def step_table(runs: list[Run]) -> dict[str, np.ndarray]:
    """Per step of every run: k, m, t_a, arc length (m), heading change (rad), chord (m)."""
    ks, ms, arcs, dyaws, chords = [], [], [], [], []
    for r in runs:
        p = np.asarray(r.poses, dtype=np.float64)
        a = np.asarray(r.actions, dtype=np.int64)
        if len(p) != len(a) + 1:
            raise ValueError(f"a run needs one pose more than actions, got {len(p)} poses and {len(a)} actions")
        c = np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
        dy = np.asarray(wrap_angle(np.diff(p[:, 2])))
        half = dy / 2
        ratio = np.where(np.abs(half) < 1e-9, 1.0, half / np.where(np.abs(half) < 1e-9, 1.0, np.sin(half)))
        ks.append(np.arange(len(a)))
        ms.append(a)
        arcs.append(c * ratio)
        dyaws.append(dy)
        chords.append(c)
    cat = np.concatenate
    k = cat(ks) if ks else np.zeros(0, dtype=np.int64)
    return {"k": k, "m": cat(ms) if ms else k, "t_a": k % 2, "arc": cat(arcs) if arcs else np.zeros(0),
            "dyaw": cat(dyaws) if dyaws else np.zeros(0), "chord": cat(chords) if chords else np.zeros(0)}


def _d_tilde(st: dict, b: float) -> tuple[np.ndarray, float]:
    s = ramp_factor(st["k"], b, np.float64)
    D = np.zeros((N_ACTIONS, 2))
    for m in range(N_ACTIONS):
        for ta in (0, 1):
            sel = (st["m"] == m) & (st["t_a"] == ta)
            if np.any(sel):
                D[m, ta] = np.sum(s[sel] * st["arc"][sel]) / np.sum(s[sel] ** 2)
    pred = s * D[st["m"], st["t_a"]]
    return D, float(np.sum((st["arc"] - pred) ** 2))


def fit(runs: list[Run], h: float = 0.5, reference: SurrogateModel | None = None, source: str = "") -> Fit:
    """Fit a surrogate table to runs. Entries no step observed keep the reference table's values
    (default: Table 1) and are flagged in Fit.observed."""
    st = step_table(runs)
    if len(st["k"]) == 0:
        raise ValueError("no steps to fit")
    # b > 1: the residual is smooth in log(b - 1); golden-section search on [1e-4, 10] after a coarse grid
    grid = np.exp(np.linspace(math.log(1e-4), math.log(10.0), 60))
    errs = [_d_tilde(st, 1.0 + g)[1] for g in grid]
    i = int(np.argmin(errs))
    lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, len(grid) - 1)])
    phi = (math.sqrt(5) - 1) / 2
    a, b_ = hi - phi * (hi - lo), lo + phi * (hi - lo)
    fa, fb = _d_tilde(st, 1 + math.exp(a))[1], _d_tilde(st, 1 + math.exp(b_))[1]
    for _ in range(100):
        if fa < fb:
            hi, b_, fb = b_, a, fa
            a = hi - phi * (hi - lo)
            fa = _d_tilde(st, 1 + math.exp(a))[1]
        else:
            lo, a, fa = a, b_, fb
            b_ = lo + phi * (hi - lo)
            fb = _d_tilde(st, 1 + math.exp(b_))[1]
    base = 1.0 + math.exp((lo + hi) / 2)
    D, sse = _d_tilde(st, base)
    ref = reference or SurrogateModel.default()
    A = np.zeros((N_ACTIONS, 2))
    counts = np.zeros((N_ACTIONS, 2), dtype=np.int64)
    for m in range(N_ACTIONS):
        for ta in (0, 1):
            sel = (st["m"] == m) & (st["t_a"] == ta)
            counts[m, ta] = int(np.sum(sel))
            A[m, ta] = float(np.mean(st["dyaw"][sel])) if np.any(sel) else ref.A[m, ta]
    observed = counts > 0
    D = np.where(observed, D, ref.D)
    random_runs = [r for r in runs if r.kind == "random"]
    v_paper = None
    if random_runs:
        v_paper = float(np.mean([np.max(np.hypot(*np.diff(np.asarray(r.poses)[:, :2], axis=0).T)) / h for r in random_runs]))
    model = SurrogateModel(ref.X.copy(), D, A, h, float(np.mean(D) / h), base, source,
                           {"fit": {"steps": int(len(st["k"])), "unobserved": [[int(m), int(t)] for m, t in np.argwhere(~observed)],
                                    "V_max_paper_rule": v_paper}})
    return Fit(model, counts, v_paper, math.sqrt(sse / len(st["k"])), observed)
