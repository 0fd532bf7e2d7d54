"""Projection of the fish on its path and the guidance angles of section 3.1, as NOTES.md fixes them.

- P: the projection of p on the path. On a curve it is searched among samples in a window
  around the previous projection (so a path passing near itself cannot make P jump), then refined
  on the exact Bezier curve by Newton's method on (B(w) - p) . B'(w) = 0. On a straight path
  (degree 1) it is computed in closed form. Either way P is clamped to the path's ends.
- d: signed |pP|, positive when p is on the RIGHT of the directed path.
- alpha: heading minus the direction of the tangent ray l_P. beta: direction of p->q minus the
  direction of l_P, q the first point after P (along the path) at distance R_E from p; q = P when
  P itself is already R_E or more away, and q is the path's end point when the circle meets no
  point ahead.
- All angles wrapped to (-pi, pi].

Array-namespace code, batched over N fish. Fish n follows path `rows[n]` of the PathTable
(default: path n), so many fish can share a few paths without copying their samples. One fish
given as plain floats (guidance's `Follower`, the env's start of a few fish) runs the same
equations on `SCALAR`, on path 0 or on the path `rows` names (an int); only the sample searches
have a form of their own there (`_refine_one`, `_lookahead_one`: the same samples in the same
order, held to the batch's numbers by the tests).

A batch reads its search windows as views of the table's padded sample rows (no index arithmetic
per sample) and evaluates the curve near the nearest sample from the table's Taylor coefficients
by Horner's rule (elementwise operations only): the same numbers as the Bernstein sum (to
rounding; the tests hold the two to 1e-9), several times fewer operations, and code a compiler
fuses into one loop over the fish.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from koi.services.arrays import SCALAR, array_namespace, compiling, windows
from koi.services.guidance.bezier import LocalCurve, evaluate_local
from koi.services.guidance.path import COARSE, PathTable
from koi.services.angles import wrap_angle

R_E = 0.643
"""Radius of the look-ahead circle and of the path boundary (R_B = R_E), metres."""

WINDOW_BACK = 0.3
"""How far behind the previous projection the search looks, metres along the path."""
WINDOW_AHEAD = 0.8
"""How far ahead of the previous projection the search looks, metres (a step is <= 0.17 m)."""
LOOKAHEAD_SPAN = 3.0
"""How far ahead of P the search for q looks, metres along the path."""
LOOKAHEAD_STRIDE = COARSE
"""The search for q tests every 5th sample (5 cm); the crossing is then refined on the curve."""

NEWTON_ITERS = 4
"""Newton iterations refining P from the nearest sample (<= 5 mm away): quadratic convergence."""
ROOT_ITERS = 5
"""Newton iterations refining q inside the bracket of samples where the circle is crossed."""
INSIDE_MARGIN = 1e-3
"""m: what one fish's search for q allows for the samples' arc lengths (j * ds to about 1e-6 m) and
rounding when it skips samples it can prove inside the circle."""
CONVERGED_W = 1e-8
"""One fish on floats stops its Newton iterations (P's and q's) at the first step shorter than this
(in w): they converge quadratically (a step of 1e-8 leaves an error of about 1e-16, measured on
paper curves with offsets to 0.4 m), and a step of 0 repeats itself. A batch runs them all."""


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


FIELDS = ("px", "py", "w", "tx", "ty", "i", "at_end")


def _row(a, rows):
    return a if rows is None else a[rows]


def _gather(a, idx, rows, xp):
    """a[rows[n], idx[n, j]] for [N, J] indices (a: [paths, S])."""
    if rows is None:
        if a.shape[0] == 1:  # one path (guidance's table): plain indexing, cheaper than take_along_axis
            return a[0][idx]
        return xp.take_along_axis(a, idx, axis=1)
    return a[rows[:, None], idx]


def namespace_of(x, table: PathTable):
    """SCALAR for one fish given as plain floats (on path `rows` of the table, an int, default 0:
    `_path_row`), else the namespace of the fish's arrays and the table's."""
    return SCALAR if type(x) is float else array_namespace(x, table.px)


def _path_row(table: PathTable, rows):
    """The path one fish on floats follows: `PathTable.row0`, or row `rows` (an int) of the table."""
    return table.row0 if rows is None else table.row(rows)


def is_line(table: PathTable) -> bool:
    """Whether every path of the table is a straight segment (degree 1): closed forms apply."""
    return table.P.shape[-2] == 2


def project(table: PathTable, x, y, i_prev, rows=None, back: float = WINDOW_BACK, ahead: float = WINDOW_AHEAD) -> Projection:
    """Project points (x, y) [N] (m) on their paths, searching samples from `back` metres behind
    to `ahead` metres past sample i_prev [N]. `locate` searches the whole path. One fish as floats
    (x, y, and i_prev an int; rows None or an int) gives a Projection of plain numbers."""
    xp = namespace_of(x, table)
    if is_line(table):
        return _project_line(table, x, y, rows, xp)
    nb, na = int(round(back / table.ds)), int(round(ahead / table.ds))
    if xp is SCALAR:
        row = _path_row(table, rows)
        return _refine_one(row, x, y, min(max(i_prev - nb, 0), row.last), min(i_prev + na, row.last))
    if nb > table.pad or na > table.pad_after:
        raise ValueError(f"a window of {back} m back and {ahead} m ahead exceeds the path table's padding")
    i_prev = xp.clip(i_prev, 0, table.n_samples - 1)  # a sample of the table (the view reads no further)
    return _refine(table, x, y, i_prev - nb, nb + na + 1, rows, xp)


def locate(table: PathTable, x, y, rows=None) -> Projection:
    """Project on the whole path (used for the first pose of a run)."""
    xp = namespace_of(x, table)
    if is_line(table):
        return _project_line(table, x, y, rows, xp)
    if xp is SCALAR:
        row = _path_row(table, rows)
        return _refine_one(row, x, y, 0, row.last)
    return _refine(table, x, y, xp.zeros_like(x, dtype=xp.int64), table.n_samples, rows, xp)


def _line(table: PathTable, rows, xp):
    """(ax, ay, tx, ty, L) of each fish's straight path: its start (m), unit direction and length (m)."""
    if xp is SCALAR:
        return _path_row(table, rows).line
    c = _row(table.line, rows)  # [N, 5], made once with the table (the same numbers as computing them here)
    return c[:, 0], c[:, 1], c[:, 2], c[:, 3], c[:, 4]


def _project_line(table: PathTable, x, y, rows, xp) -> Projection:
    ax, ay, tx, ty, L = _line(table, rows, xp)
    s = xp.clip((x - ax) * tx + (y - ay) * ty, 0.0, None)
    s = xp.minimum(s, L)
    i = xp.astype(xp.round(s / table.ds), xp.int64)
    return Projection(ax + s * tx, ay + s * ty, s / L, tx, ty, i, s >= L)


def _offsets(table: PathTable, start, rows, xp):
    """Where each fish's sample `start` [N] (which may lie before the path or past its end) sits in
    the table's padded rows."""
    row_len = table.pad + table.n_samples + table.pad_after
    if rows is None:
        rows = xp.zeros_like(start) if table.n_paths == 1 else xp.arange(start.shape[0], dtype=start.dtype,
                                                                         device=start.device)
    return rows * row_len + (table.pad + start)


def _samples(table: PathTable, start, width: int, rows, xp, step: int = 1):
    """The sample positions clip(start + step * j, 0, last) of each fish's path for j < width, as
    ([N, width], [N, width]) in m: rows of views of the padded samples (`PathTable.px_pad`), which
    repeat the first sample before the path and the end point after it."""
    at = _offsets(table, start, rows, xp)
    if step == COARSE:  # the decimated rows: every COARSE-th sample from `at` is contiguous there
        m = table.px_coarse.shape[0] // COARSE
        at = (at % COARSE) * m + at // COARSE
        return windows(table.px_coarse, width)[at], windows(table.py_coarse, width)[at]
    return windows(table.px_pad, width, step)[at], windows(table.py_pad, width, step)[at]


def _refine(table: PathTable, x, y, start, width: int, rows, xp) -> Projection:
    """The nearest of the samples clip(start + j, 0, last), j < width (the first of equal ones),
    then Newton's method on the curve from there."""
    cx, cy = _samples(table, start, width, rows, xp)
    dist2 = (cx - x[:, None]) ** 2 + (cy - y[:, None]) ** 2
    last = _row(table.n_valid, rows)[:, None] - 1
    i = xp.minimum(xp.clip(start[:, None] + _argmin_rows(dist2, xp)[:, None], 0, None), last)  # [N, 1] nearest sample
    lo = _gather(table.w, xp.clip(i - 1, 0, None), rows, xp)[:, 0]
    hi = _gather(table.w, xp.minimum(i + 1, last), rows, xp)[:, 0]
    w = _gather(table.w, i, rows, xp)[:, 0]
    w, px, py, tx, ty = _per_fish(_foot, table, rows, (i[:, 0], w), (x, y, w, lo, hi), xp)
    return Projection(px, py, w, tx, ty, i[:, 0], w >= 1.0)


def _argmin_rows(dist2, xp):
    """argmin of each row of dist2 [N, J], squared distances (>= 0, or NaN): the index of the first
    of its smallest values.

    Compiled in float32, one integer min instead, with the same index: a non-negative float32's bits
    read as an integer order as its value, so (bits << b) | j is least over a row at the first
    smallest value. (A NaN's bits lie above every number's; a row holds NaN only when the point is
    NaN, and then only NaN: j = 0, as argmin.) The compiler's argmin reduction was a fifth of a
    compiled curve step's time (perf, 65,536 fish); this min takes the step's graph to 0.81 of it."""
    if not (compiling() and dist2.dtype == xp.float32):
        return xp.argmin(dist2, axis=1)
    import torch

    width = dist2.shape[1]
    b = max(1, (width - 1).bit_length())
    key = (dist2.view(torch.int32).to(torch.int64) << b) | torch.arange(width, dtype=torch.int64, device=dist2.device)
    return torch.amin(key, dim=1) & ((1 << b) - 1)


def _refine_one(row, x: float, y: float, lo: int, hi: int) -> Projection:
    """`_refine` for one fish on floats: the nearest of the samples lo..hi (the window, a slice of
    the path's samples), then the same Newton refinement."""
    dist2 = (row.px[lo:hi + 1] - x) ** 2 + (row.py[lo:hi + 1] - y) ** 2
    i = lo + int(dist2.argmin())
    wl = row.w_list
    w, px, py, tx, ty = _foot(LocalCurve(row.taylor[i], wl[i]), x, y, wl[i], wl[max(i - 1, 0)],
                              wl[min(i + 1, row.last)], SCALAR)
    return Projection(px, py, w, tx, ty, i, w >= 1.0)


def _local(table: PathTable, i, w0, rows, xp) -> LocalCurve:
    """Each fish's curve about its sample i [N] (parameter w0 [N]): the table's Taylor
    coefficients there, gathered once for a whole refinement."""
    S = table.px.shape[1]
    if rows is None:
        flat = i if table.px.shape[0] == 1 else xp.arange(i.shape[0], dtype=i.dtype, device=i.device) * S + i
    else:
        flat = rows * S + i
    return LocalCurve(xp.take(table.taylor, flat, axis=2), w0)


def _per_fish(fn, table: PathTable, rows, at, arrays, xp, *constants):
    """fn(curve, *arrays, *constants, xp) on the batch (arrays [N]; the curve each fish's
    `LocalCurve` about its sample at = (i, w0)), or for one fish in numpy on plain floats (xp =
    SCALAR, the curve a `LocalCurve` on floats): the same lines either way, the float path several times
    faster at size 1. Returns fn's outputs as arrays [N]."""
    if xp is np and arrays[0].shape[0] == 1:
        dtype = arrays[0].dtype
        c = _local(table, *at, rows, xp).c[:, :, 0]
        try:
            curve = LocalCurve((c[:, 0] + 1j * c[:, 1]).tolist(), float(at[1][0]))
            out = fn(curve, *(float(a[0]) for a in arrays), *constants, SCALAR)
            return tuple(np.asarray([o], dtype=dtype) for o in out)
        except (ArithmeticError, ValueError):
            pass  # a float overflow or domain error (a point far out): the arrays give inf / nan instead
    return fn(_local(table, *at, rows, xp), *arrays, *constants, xp)


def _foot(P, x, y, w, lo, hi, xp):
    """P (a `LocalCurve`) on the curve: Newton's method on (B(w) - p) . B'(w) = 0 from w, kept inside [lo, hi].
    Returns (w, px, py, tx, ty): the parameter, the point and the unit tangent there."""
    one = xp is SCALAR
    for _ in range(NEWTON_ITERS):
        (bx, by), (dx, dy), (ddx, ddy) = evaluate_local(P, w, 2)
        rx, ry = bx - x, by - y
        f = rx * dx + ry * dy
        fp = (dx * dx + dy * dy) + (rx * ddx + ry * ddy)
        ok = fp > 1e-12
        w_next = xp.minimum(xp.maximum(xp.where(ok, w - f / xp.where(ok, fp, xp.ones_like(fp)), w), lo), hi)
        if one and abs(w_next - w) < CONVERGED_W:
            w = w_next
            break
        w = w_next
    (bx, by), (dx, dy) = evaluate_local(P, w, 1)
    speed = xp.sqrt(dx * dx + dy * dy)
    speed = xp.where(speed > 1e-12, speed, xp.ones_like(speed))
    return w, bx, by, dx / speed, dy / speed


def signed_distance(x, y, proj: Projection):
    """d = |pP|, positive when p is on the right of the directed path (m)."""
    xp = array_namespace(x)
    ex, ey = x - proj.px, y - proj.py
    cross = proj.tx * ey - proj.ty * ex  # > 0 when p is on the left
    r = xp.sqrt(ex * ex + ey * ey)
    return xp.where(cross > 0, -r, r)  # (not a sign times r: numpy makes the sign float64, and d with it)


def arc_left(table: PathTable, i, rows=None):
    """The arc length from the projection P to the path's end, m (>= 0), for P's nearest sample i
    (`Projection.i`): the path's length less sample i's arc length i * ds, so to within ds / 2; 0
    at the end point (the last sample's i * ds is at least the length)."""
    xp = array_namespace(i)
    if xp is SCALAR:
        return max(_path_row(table, rows).length - i * table.ds, 0.0)
    L = _row(table.length, rows)
    return xp.clip(L - xp.astype(i, L.dtype) * table.ds, 0.0, None)


def path_angle(proj: Projection):
    """Direction of the tangent ray l_P, rad."""
    xp = array_namespace(proj.tx)
    return xp.atan2(proj.ty, proj.tx)


def lookahead(table: PathTable, x, y, proj: Projection, rows=None, radius: float = R_E, span: float = LOOKAHEAD_SPAN):
    """q = (qx, qy) in m: the first point after P along the path at distance `radius` from p (see
    the module docstring for the cases where the circle does not cross the path ahead)."""
    xp = namespace_of(x, table)
    if is_line(table):
        return _lookahead_line(table, x, y, proj, rows, radius, xp)
    n = int(round(span / (table.ds * LOOKAHEAD_STRIDE)))
    if xp is SCALAR:
        return _lookahead_one(_path_row(table, rows), x, y, proj, radius, n, table.ds)
    if n * LOOKAHEAD_STRIDE > table.pad_after:
        raise ValueError(f"a look-ahead span of {span} m exceeds the path table's padding")
    last = _row(table.n_valid, rows)[:, None] - 1
    i = proj.i[:, None]
    cx, cy = _samples(table, proj.i + LOOKAHEAD_STRIDE, n, rows, xp, LOOKAHEAD_STRIDE)  # samples i + 5, i + 10, ...
    outside = ((cx - x[:, None]) ** 2 + (cy - y[:, None]) ** 2) >= radius * radius
    first = xp.min(xp.where(outside, xp.arange(n, dtype=i.dtype, device=i.device), n), axis=1)[:, None]  # n: none outside
    found = first[:, 0] < n  # (a min over indices: several times faster than any and argmax once compiled)
    j = xp.minimum(i + (first + 1) * LOOKAHEAD_STRIDE, last)  # the first sample outside the circle
    hi = _gather(table.w, j, rows, xp)[:, 0]
    lo = xp.maximum(_gather(table.w, xp.clip(j - LOOKAHEAD_STRIDE, 0, None), rows, xp)[:, 0], proj.w)
    lo = xp.minimum(lo, hi)
    bqx, bqy = _per_fish(_crossing, table, rows, (j[:, 0], hi), (x, y, lo, hi), xp, radius)
    end = xp.minimum(i + n * LOOKAHEAD_STRIDE, last)  # no sample outside: the search's last sample
    end_x, end_y = _gather(table.px, end, rows, xp)[:, 0], _gather(table.py, end, rows, xp)[:, 0]
    qx, qy = xp.where(found, bqx, end_x), xp.where(found, bqy, end_y)
    P_out = (proj.px - x) ** 2 + (proj.py - y) ** 2 >= radius * radius
    return xp.where(P_out, proj.px, qx), xp.where(P_out, proj.py, qy)


def _crossing(P, x, y, lo, hi, radius, xp):
    """Where the curve (a `LocalCurve`) leaves the circle of `radius` round p inside the bracket [lo, hi]: a
    safeguarded Newton on g(w) = |B(w) - p|^2 - radius^2 from the secant's guess; lo itself when
    the bracket starts outside the circle. Returns the point (qx, qy)."""
    (lx, ly), = evaluate_local(P, lo, 0)
    (hx, hy), = evaluate_local(P, hi, 0)
    g_lo = xp.sqrt((lx - x) ** 2 + (ly - y) ** 2) - radius
    g_hi = xp.sqrt((hx - x) ** 2 + (hy - y) ** 2) - radius
    span_g = g_hi - g_lo
    ok = span_g > 1e-15
    frac = xp.where(ok, -g_lo / xp.where(ok, span_g, xp.ones_like(span_g)), xp.ones_like(span_g))
    w = lo + xp.clip(frac, 0.0, 1.0) * (hi - lo)
    one = xp is SCALAR
    for _ in range(ROOT_ITERS):
        (bx, by), (dx, dy) = evaluate_local(P, w, 1)
        rx, ry = bx - x, by - y
        g = (rx * rx + ry * ry) - radius * radius
        dg = 2.0 * (rx * dx + ry * dy)
        ok = xp.abs(dg) > 1e-15
        w_next = xp.minimum(xp.maximum(xp.where(ok, w - g / xp.where(ok, dg, xp.ones_like(dg)), w), lo), hi)
        if one and abs(w_next - w) < CONVERGED_W:
            w = w_next
            break
        w = w_next
    w = xp.where(g_lo >= 0, lo, w)
    (qx, qy), = evaluate_local(P, w, 0)
    return qx, qy


def _lookahead_one(row, x: float, y: float, proj: Projection, radius: float, n: int, ds: float):
    """`lookahead` for one fish on floats: the same samples tested in the same order (every
    LOOKAHEAD_STRIDE-th after P, up to n of them, clamped to the end), stopping at the first outside
    the circle, then the same crossing. The samples it can prove inside are not tested: sample
    i + j * LOOKAHEAD_STRIDE lies at most j * LOOKAHEAD_STRIDE * ds along the path from sample i (a
    chord is no longer than its arc), so at most that plus |c_i P| plus |P p| from p."""
    r2 = radius * radius
    ex, ey = proj.px - x, proj.py - y
    e2 = ex * ex + ey * ey
    if e2 >= r2:  # P itself is outside the circle: q = P
        return proj.px, proj.py
    pxl, pyl, last = row.px_list, row.py_list, row.last
    i = proj.i
    cx, cy = pxl[i] - proj.px, pyl[i] - proj.py
    reach = radius - math.sqrt(e2) - math.sqrt(cx * cx + cy * cy) - INSIDE_MARGIN
    first = min(max(1, int(reach / (LOOKAHEAD_STRIDE * ds))), n)  # samples j < first are inside
    for j in range(first, n + 1):
        ij = min(i + j * LOOKAHEAD_STRIDE, last)
        cx, cy = pxl[ij] - x, pyl[ij] - y
        if cx * cx + cy * cy >= r2:
            wl = row.w_list
            hi = wl[ij]
            lo = min(max(wl[max(ij - LOOKAHEAD_STRIDE, 0)], proj.w), hi)
            return _crossing(LocalCurve(row.taylor[ij], hi), x, y, lo, hi, radius, SCALAR)
        if ij == last:
            break
    end = min(i + n * LOOKAHEAD_STRIDE, last)  # no sample outside: the search's last sample
    return pxl[end], pyl[end]


def _lookahead_line(table: PathTable, x, y, proj: Projection, rows, radius: float, xp):
    ax, ay, _, _, L = _line(table, rows, xp)
    s = (x - ax) * proj.tx + (y - ay) * proj.ty  # unclamped arc position of p's foot
    h = (x - ax) * proj.ty - (y - ay) * proj.tx  # distance to the infinite line
    s_P = proj.w * L
    reach = radius * radius - h * h
    s_q = xp.where(reach > 0, s + xp.sqrt(xp.clip(reach, 0.0, None)), s_P)
    s_P_out = (x - proj.px) ** 2 + (y - proj.py) ** 2 >= radius * radius
    s_q = xp.where(s_P_out, s_P, xp.maximum(s_q, s_P))
    s_q = xp.minimum(s_q, L)
    return ax + s_q * proj.tx, ay + s_q * proj.ty


def angles(x, y, yaw, qx, qy, proj: Projection):
    """(alpha, beta) in rad, wrapped to (-pi, pi]."""
    xp = array_namespace(x)
    theta_p = path_angle(proj)
    alpha = wrap_angle(yaw - theta_p)
    beta = wrap_angle(xp.atan2(qy - y, qx - x) - theta_p)
    return alpha, beta
