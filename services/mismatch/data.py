"""Recordings to steps: the measured motion of every step the recordings hold, aligned by time.

Poses come at the camera's rate without `k` (a tracker's), so a step is found from its action:
step k of a run starts at the action's `stamp` t0 and ends at the next action's (k + 1) stamp t1.
The pose at any time is a local linear fit (weighted, over +-`WINDOW_S`) of the frames around it,
which averages the camera's noise and bridges dropped frames; headings are unwrapped within a run.
Each step keeps its start pose, the poses at fractions `TAUS` of the step (the last one, tau = 1, is
the next step's start) and what the effects need: k, the action m and the previous one, the
previous step's measured turn, and the session time (s since the file's first message).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from koi.services.record.mcapfile import Recording, RecordingError
from koi.services.sim.surrogate import ramp_factor

TAUS = np.array([0.25, 0.5, 0.75, 1.0])
"""Fractions of a step at which the measured pose is compared with the simulator's."""
WINDOW_S = 0.1
"""Half width of the pose fit around a time, s (up to five frames at 25 Hz)."""
MIN_FRAMES = 3


class MismatchInputError(ValueError):
    """Recordings that cannot be analysed; the text names the file and the problem."""


@dataclass
class Track:
    """One fish's frames in one file: t (s, stamps), x, y (m), yaw (rad, wrapped)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray


@dataclass
class RunData:
    """One run: its actions (k, t0 stamp, m) and the frames of its time window."""

    session: int
    run: int
    fish: str
    k: np.ndarray
    t: np.ndarray
    m: np.ndarray
    t_session0: float  # the file's first message, s (session clock zero)
    frames: Track
    path: list | None = None


@dataclass
class Steps:
    """N steps (arrays over N; samples [N, S] at TAUS)."""

    run: np.ndarray  # index into runs
    k: np.ndarray
    m: np.ndarray
    m_prev: np.ndarray  # -1 at k = 0
    turn_prev: np.ndarray  # measured turn of the previous step, rad (0 at k = 0)
    t0: np.ndarray  # s, session clock
    dt: np.ndarray  # step duration t1 - t0, s
    x0: np.ndarray
    y0: np.ndarray
    yaw0: np.ndarray
    X: np.ndarray  # [N, S] measured poses at t0 + tau dt
    Y: np.ndarray
    YAW: np.ndarray  # unwrapped continuously from yaw0
    ok: np.ndarray  # [N, S] bool: enough frames around the sample
    runs: list = field(default_factory=list)
    D: np.ndarray | None = None  # per-step tables [N, 7, 2] (a reference simulator), or None: the table's
    A: np.ndarray | None = None
    rot: np.ndarray | None = None  # [N] rad: the reference's chord direction off the arc's (head yaw with the beat)
    shape: np.ndarray | None = None  # [N, S, 3]: the reference's pose at TAUS off its arc (m, m body frame; rad)
    lag_grid: np.ndarray | None = None  # [L] s: command delays the reference was also run at (or None)
    lag_refs: tuple | None = None  # (D [L, N, 7, 2], A, rot [L, N], shape [L, N, S, 3]) at each of lag_grid

    def __len__(self) -> int:
        return len(self.k)

    def take(self, mask) -> "Steps":
        idx = np.flatnonzero(mask)
        kw = {f: getattr(self, f)[idx] for f in ("run", "k", "m", "m_prev", "turn_prev", "t0", "dt", "x0", "y0", "yaw0",
                                                 "X", "Y", "YAW", "ok")}
        return Steps(**kw, runs=self.runs, D=None if self.D is None else self.D[idx],
                     A=None if self.A is None else self.A[idx], rot=None if self.rot is None else self.rot[idx],
                     shape=None if self.shape is None else self.shape[idx], lag_grid=self.lag_grid,
                     lag_refs=None if self.lag_refs is None else tuple(a[:, idx] for a in self.lag_refs))

    def at_lag(self, lag: float) -> "Steps":
        """These steps with the reference run at command delay `lag` (s), interpolated linearly
        between `lag_grid`'s (clamped to its ends); the steps themselves if there is no grid."""
        if self.lag_grid is None:
            return self
        g = self.lag_grid
        i = int(np.clip(np.searchsorted(g, lag) - 1, 0, len(g) - 2))
        w = float(np.clip((lag - g[i]) / (g[i + 1] - g[i]), 0.0, 1.0))
        D, A, rot, shape = ((1.0 - w) * a[i] + w * a[i + 1] for a in self.lag_refs)
        return replace(self, D=D, A=A, rot=rot, shape=shape)


def fit_pose(track: Track, tq: np.ndarray, window: float = WINDOW_S):
    """Poses at times tq (s) by a triangular-weighted linear fit of the frames within `window`:
    (x, y, yaw, ok); yaw is continuous (the track's yaw must be unwrapped)."""
    t = track.t
    n = len(t)
    tq = np.asarray(tq, dtype=np.float64)
    if n == 0:
        z = np.zeros(tq.shape)
        return z, z, z, np.zeros(tq.shape, dtype=bool)
    i = np.searchsorted(t, tq)
    offs = np.arange(-4, 4)
    idx = np.clip(i[..., None] + offs, 0, n - 1)
    dt = t[idx] - tq[..., None]
    w = np.clip(1.0 - np.abs(dt) / window, 0.0, None)
    # a frame taken twice by the clip counts once
    dup = np.zeros(idx.shape, dtype=bool)
    dup[..., 1:] = idx[..., 1:] == idx[..., :-1]
    w = np.where(dup, 0.0, w)
    cnt = (w > 0).sum(-1)
    sw = w.sum(-1)
    sw_safe = np.where(sw > 0, sw, 1.0)
    mt = (w * dt).sum(-1) / sw_safe
    vt = (w * (dt - mt[..., None]) ** 2).sum(-1) / sw_safe

    def one(v):
        vals = v[idx]
        mv = (w * vals).sum(-1) / sw_safe
        cov = (w * (dt - mt[..., None]) * (vals - mv[..., None])).sum(-1) / sw_safe
        slope = np.where(vt > 1e-8, cov / np.where(vt > 1e-8, vt, 1.0), 0.0)
        return mv - slope * mt

    ok = (cnt >= MIN_FRAMES) & (vt > 1e-6)
    return one(track.x), one(track.y), one(track.yaw), ok


def load(paths, fish: str | None = None, prefix: str | None = None) -> tuple[list[RunData], list[dict], list[str]]:
    """Runs of every file (and fish), the inputs' descriptions and warnings. Raises
    MismatchInputError for a file that is no recording or holds nothing to analyse. Messages are
    typed by the file's Koi metadata or else by their key, under any prefix (or only `prefix`)."""
    runs: list[RunData] = []
    inputs, warnings = [], []
    for si, p in enumerate(paths):
        try:
            rec = Recording(p)
        except RecordingError as exc:
            raise MismatchInputError(str(exc)) from None
        warnings += rec.warnings
        poses: dict[str, list] = {}
        acts: dict[tuple, dict] = {}
        resets: dict[tuple, float] = {}
        paths_by_fish: dict[str, list] = {}
        t_first = None
        dropped = 0
        for msg in rec.messages():
            if msg.type not in ("pose", "action", "reset", "path"):
                continue
            if msg.topic.endswith("/truth") or (prefix and not msg.topic.startswith(prefix.rstrip("/") + "/")):
                continue
            try:
                body = msg.decode()
            except Exception:
                dropped += 1
                continue
            if fish and body.fish != fish:
                continue
            stamp = getattr(body, "stamp", None)
            t = float(stamp) if stamp is not None else msg.publish_time
            t_first = t if t_first is None else min(t_first, t)
            if msg.type == "pose":
                poses.setdefault(body.fish, []).append((t, body.x, body.y, body.yaw))
            elif msg.type == "action":
                acts.setdefault((body.fish, body.run), {})[body.k] = (t, body.m)
            elif msg.type == "reset":
                resets[(body.fish, body.run)] = msg.log_time
            elif msg.type == "path":
                paths_by_fish.setdefault(body.fish, []).append(body.control_points)
        if dropped:
            warnings.append(f"{p}: {dropped} message(s) that do not decode were skipped")
        n_before = len(runs)
        for f, plist in poses.items():
            arr = np.array(sorted(plist))
            _, keep = np.unique(arr[:, 0], return_index=True)
            arr = arr[keep]
            for (ff, run), a in sorted(acts.items(), key=lambda kv: min(v[0] for v in kv[1].values())):
                if ff != f or len(a) < 2:
                    continue
                ks = np.array(sorted(a))
                ts = np.array([a[k][0] for k in ks])
                ms = np.array([a[k][1] for k in ks])
                lo, hi = ts[0] - 0.5, ts[-1] + 1.0
                sel = (arr[:, 0] >= lo) & (arr[:, 0] <= hi)
                fr = arr[sel]
                if len(fr) < 4:
                    continue
                track = Track(fr[:, 0], fr[:, 1], fr[:, 2], np.unwrap(fr[:, 3]))
                runs.append(RunData(si, int(run), f, ks, ts, ms, float(t_first), track))
        inputs.append({"file": str(p), "prefix": rec.prefix, "runs": len(runs) - n_before,
                       "poses": int(sum(len(v) for v in poses.values())),
                       "actions": int(sum(len(v) for v in acts.values())),
                       "truncated": bool(rec.truncated)})
        if len(runs) == n_before:
            warnings.append(f"{p}: no run with both actions and poses (nothing of it is analysed)")
    if not runs:
        raise MismatchInputError("no run in the input has both actions and poses: nothing to analyse "
                                 "(a run needs its actions and the fish's poses on <prefix>/<fish>/pose)")
    return runs, inputs, warnings


def steps_of(runs: list[RunData], h: float) -> Steps:
    """Every step with a next action (k + 1) of its run within 1.5 h, measured at TAUS."""
    cols = {f: [] for f in ("run", "k", "m", "m_prev", "turn_prev", "t0", "dt", "x0", "y0", "yaw0", "X", "Y", "YAW", "ok")}
    for ri, r in enumerate(runs):
        nxt = np.searchsorted(r.k, r.k + 1)
        has = (nxt < len(r.k))
        nxt_c = np.minimum(nxt, len(r.k) - 1)
        has &= r.k[nxt_c] == r.k + 1
        dt = r.t[nxt_c] - r.t
        has &= (dt > 0.5 * h) & (dt < 1.5 * h)
        idx = np.flatnonzero(has)
        if len(idx) == 0:
            continue
        t0, d = r.t[idx], dt[idx]
        x0, y0, yaw0, ok0 = fit_pose(r.frames, t0)
        tq = t0[:, None] + TAUS[None, :] * d[:, None]
        X, Y, YAW, ok = fit_pose(r.frames, tq)
        prev = np.searchsorted(r.k, r.k[idx] - 1)
        prev_c = np.minimum(prev, len(r.k) - 1)
        has_prev = (r.k[prev_c] == r.k[idx] - 1) & (r.k[idx] > 0)
        m_prev = np.where(has_prev, r.m[prev_c], -1)
        # the previous step's measured turn: heading now minus heading at its start
        _, _, yaw_p, ok_p = fit_pose(r.frames, r.t[prev_c])
        turn_prev = np.where(has_prev & ok_p, yaw0 - yaw_p, 0.0)
        keep = ok0
        cols["run"].append(np.full(keep.sum(), ri))
        for name, v in (("k", r.k[idx]), ("m", r.m[idx]), ("m_prev", m_prev), ("turn_prev", turn_prev),
                        ("t0", t0 - r.t_session0), ("dt", d), ("x0", x0), ("y0", y0), ("yaw0", yaw0), ("X", X), ("Y", Y),
                        ("YAW", YAW), ("ok", ok)):
            cols[name].append(v[keep])
    if not cols["run"]:
        raise MismatchInputError("no complete step (an action followed by its run's next one) in the input")
    out = {k: np.concatenate(v) for k, v in cols.items()}
    out["k"] = out["k"].astype(np.int64)
    out["m"] = out["m"].astype(np.int64)
    out["m_prev"] = out["m_prev"].astype(np.int64)
    return Steps(**out, runs=runs)


def with_reference(steps: Steps, table, s_ref: np.ndarray, a_ref: np.ndarray, rot: np.ndarray | None = None) -> Steps:
    """Steps whose simulator is a reference run (the physics fish under the same actions) rather
    than the table: per-step tables D, A [N, 7, 2] equal to `table`'s but with the entries this step
    (m, t_a) and its previous command (m_prev, t_a) use set to the reference's arc length (divided by
    the ramp, which the step multiplies back) and turn. s_ref, a_ref: [N, 2] for (this step, the
    previous one), m and rad; rot [N]: how far (rad) the reference's chord points off the arc's.
    Returns new Steps (the input is left as it is)."""
    n = len(steps)
    D = np.broadcast_to(table.D, (n, 7, 2)).copy()
    A = np.broadcast_to(table.A, (n, 7, 2)).copy()
    ta = steps.k % 2
    ramp = ramp_factor(steps.k, table.ramp_base, np.float64)
    rows = np.arange(n)
    prev = steps.m_prev >= 0
    D[rows[prev], steps.m_prev[prev], ta[prev]] = s_ref[prev, 1] / ramp[prev]
    A[rows[prev], steps.m_prev[prev], ta[prev]] = a_ref[prev, 1]
    D[rows, steps.m, ta] = s_ref[:, 0] / ramp
    A[rows, steps.m, ta] = a_ref[:, 0]
    out = steps.take(np.ones(n, dtype=bool))
    out.D, out.A, out.rot = D, A, rot
    return out
