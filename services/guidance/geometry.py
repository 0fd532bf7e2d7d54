"""Projection of the fish on its path and the guidance angles of section 3.1, as NOTES.md fixes them.

- P: the projection of p on the path, searched in a window of samples around the previous
  projection (so a path passing near itself cannot make P jump), then refined on the exact
  Bezier curve by Newton's method on (B(w) - p) . B'(w) = 0.
- d: signed |pP|, positive when p is on the RIGHT of the directed path.
- alpha: heading minus the direction of the tangent ray l_P. beta: direction of p->q minus the
  direction of l_P, q the first intersection after P (along the path) of the circle of radius R_E
  around p with the path, or the path's end point when the circle meets no point ahead.
- All angles wrapped to (-pi, pi].

Array-namespace code, batched over N fish (one path each in a PathTable).
"""

from __future__ import annotations

from dataclasses import dataclass

from array_api_compat import array_namespace

from services.guidance.bezier import evaluate
from services.guidance.path import PathTable
from services.sim.surrogate import wrap_angle

R_E = 0.643
"""Radius of the look-ahead circle and of the path boundary (R_B = R_E), metres."""

WINDOW_BACK = 0.3
"""How far behind the previous projection the search looks, metres along the path."""
WINDOW_AHEAD = 0.8
"""How far ahead of the previous projection the search looks, metres (a step is <= 0.17 m)."""
LOOKAHEAD_SPAN = 3.0
"""How far ahead of P the search for q looks, metres along the path."""

NEWTON_ITERS = 4
"""Newton iterations refining P from the nearest sample (<= 5 mm away): quadratic convergence."""
ROOT_ITERS = 4
"""Newton iterations refining q from the crossing of the 1 cm sample bracket."""


@dataclass
class Projection:
    """P = (px, py) in m, its Bezier parameter w, the unit tangent (tx, ty), the index i of the
    nearest sample (the progress to track), and at_end (P is the path's end point)."""

    px: object
    py: object
    w: object
    tx: object
    ty: object
    i: object
    at_end: object


def _gather(a, idx, xp):
    return xp.take_along_axis(a, idx, axis=1)


def project(table: PathTable, x, y, i_prev, back: float = WINDOW_BACK, ahead: float = WINDOW_AHEAD) -> Projection:
    """Project points (x, y) [N] (m) on the paths, searching samples from back metres behind to
    ahead metres past sample i_prev [N]. `locate` searches the whole path."""
    xp = array_namespace(x, table.px)
    nb, na = int(round(back / table.ds)), int(round(ahead / table.ds))
    offsets = xp.arange(-nb, na + 1, dtype=xp.int64)
    last = table.n_valid[:, None] - 1
    idx = xp.clip(i_prev[:, None] + offsets[None, :], 0, None)
    idx = xp.minimum(idx, last)
    return _refine(table, x, y, idx, xp)


def locate(table: PathTable, x, y) -> Projection:
    """Project on the whole path (used for the first pose of a run)."""
    xp = array_namespace(x, table.px)
    idx = xp.arange(table.n_samples, dtype=xp.int64)[None, :]
    idx = xp.minimum(xp.broadcast_to(idx, (x.shape[0], table.n_samples)), table.n_valid[:, None] - 1)
    return _refine(table, x, y, idx, xp)


def _refine(table: PathTable, x, y, idx, xp) -> Projection:
    cx, cy = _gather(table.px, idx, xp), _gather(table.py, idx, xp)
    dist2 = (cx - x[:, None]) ** 2 + (cy - y[:, None]) ** 2
    j = xp.argmin(dist2, axis=1)[:, None]
    i = _gather(idx, j, xp)  # [N, 1] nearest sample index
    last = table.n_valid[:, None] - 1
    lo = _gather(table.w, xp.clip(i - 1, 0, None), xp)[:, 0]
    hi = _gather(table.w, xp.minimum(i + 1, last), xp)[:, 0]
    w = _gather(table.w, i, xp)[:, 0]
    p = xp.stack([x, y], axis=-1)
    for _ in range(NEWTON_ITERS):
        B, dB, ddB = evaluate(table.P, w, 2)
        r = B - p
        f = xp.sum(r * dB, axis=-1)
        fp = xp.sum(dB * dB, axis=-1) + xp.sum(r * ddB, axis=-1)
        ok = fp > 1e-12
        w = xp.where(ok, w - f / xp.where(ok, fp, xp.ones_like(fp)), w)
        w = xp.minimum(xp.maximum(w, lo), hi)
    B, dB = evaluate(table.P, w, 1)
    speed = xp.sqrt(xp.sum(dB * dB, axis=-1))
    speed = xp.where(speed > 1e-12, speed, xp.ones_like(speed))
    return Projection(B[:, 0], B[:, 1], w, dB[:, 0] / speed, dB[:, 1] / speed, i[:, 0], w >= 1.0)


def signed_distance(x, y, proj: Projection):
    """d = |pP|, positive when p is on the right of the directed path (m)."""
    xp = array_namespace(x)
    ex, ey = x - proj.px, y - proj.py
    cross = proj.tx * ey - proj.ty * ex  # > 0 when p is on the left
    return xp.where(cross > 0, -1.0, 1.0) * xp.sqrt(ex * ex + ey * ey)


def path_angle(proj: Projection):
    """Direction of the tangent ray l_P, rad."""
    xp = array_namespace(proj.tx)
    return xp.atan2(proj.ty, proj.tx)


def lookahead(table: PathTable, x, y, proj: Projection, radius: float = R_E, span: float = LOOKAHEAD_SPAN):
    """q: the first point after P along the path at distance `radius` (m) from p, or the path's
    end point (the last point searched) when the circle meets no point ahead. Returns (qx, qy)."""
    xp = array_namespace(x, table.px)
    n = int(round(span / table.ds))
    last = table.n_valid[:, None] - 1
    idx = xp.minimum(proj.i[:, None] + xp.arange(1, n + 1, dtype=xp.int64)[None, :], last)
    cx, cy = _gather(table.px, idx, xp), _gather(table.py, idx, xp)
    outside = ((cx - x[:, None]) ** 2 + (cy - y[:, None]) ** 2) >= radius * radius
    found = xp.any(outside, axis=1)
    first = xp.argmax(xp.astype(outside, xp.int8), axis=1)[:, None]
    j = _gather(idx, first, xp)
    hi = _gather(table.w, j, xp)[:, 0]
    lo = xp.maximum(_gather(table.w, xp.clip(j - 1, 0, None), xp)[:, 0], proj.w)
    lo = xp.minimum(lo, hi)
    # safeguarded Newton on g(w) = |B(w) - p|^2 - radius^2 inside the bracket [lo, hi]
    p = xp.stack([x, y], axis=-1)
    (Blo,), (Bhi,) = evaluate(table.P, lo), evaluate(table.P, hi)
    g_lo = xp.sqrt(xp.sum((Blo - p) ** 2, axis=-1)) - radius
    g_hi = xp.sqrt(xp.sum((Bhi - p) ** 2, axis=-1)) - radius
    span = g_hi - g_lo
    frac = xp.where(span > 1e-15, -g_lo / xp.where(span > 1e-15, span, xp.ones_like(span)), xp.ones_like(span))
    w = lo + xp.clip(frac, 0.0, 1.0) * (hi - lo)
    for _ in range(ROOT_ITERS):
        B, dB = evaluate(table.P, w, 1)
        r = B - p
        g = xp.sum(r * r, axis=-1) - radius * radius
        dg = 2.0 * xp.sum(r * dB, axis=-1)
        ok = xp.abs(dg) > 1e-15
        w = xp.where(ok, w - g / xp.where(ok, dg, xp.ones_like(dg)), w)
        w = xp.minimum(xp.maximum(w, lo), hi)
    (Bq,) = evaluate(table.P, w)
    end_x = _gather(table.px, idx[:, -1:], xp)[:, 0]
    end_y = _gather(table.py, idx[:, -1:], xp)[:, 0]
    return xp.where(found, Bq[:, 0], end_x), xp.where(found, Bq[:, 1], end_y)


def angles(x, y, yaw, qx, qy, proj: Projection):
    """(alpha, beta) in rad, wrapped to (-pi, pi]."""
    xp = array_namespace(x)
    theta_p = path_angle(proj)
    alpha = wrap_angle(yaw - theta_p)
    beta = wrap_angle(xp.atan2(qy - y, qx - x) - theta_p)
    return alpha, beta


