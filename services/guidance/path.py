"""A batch of paths sampled at uniform arc length, the form projection works on.

Curves of different degrees share one array by exact degree elevation; paths of different
lengths share one sample count by repeating their end point. Built once per path with numpy
(`build`), then moved to any array namespace or device (`to`).

Beside the samples, each sample carries the curve's Taylor coefficients about its own parameter
(`taylor`): the same polynomial as the control points, written so that a batch of fish evaluates
it near that sample by Horner's rule, a few elementwise operations per degree (the Bernstein sum
costs a basis of n+1 values per fish and a reduction over it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from koi.services.guidance.bezier import elevate, evaluate

DS = 0.01
"""Spacing of the path samples along the arc, metres. The sample polygon sags by at most
ds^2 / (8 R), 0.025 mm at R = 0.5 m; projection then refines on the exact curve."""
PAD_BEHIND = 0.5
"""How far before a path's start its padded sample rows repeat the first sample, metres (the
projection's window looks at most this far behind)."""
COARSE = 5
"""The stride of the look-ahead's coarse search, samples: the padded rows are also kept decimated
by it (`PathTable.px_coarse`), so that search reads contiguous memory too."""
PAD_AHEAD = 3.2
"""How far past a path's last valid sample its padded rows repeat the end point, metres (the
window and the look-ahead search reach at most this far ahead)."""


@dataclass(frozen=True)
class PathTable:
    """N paths. P: [N, n+1, 2] control points (m); px, py: [N, S] sample positions (m) at arc
    length j * ds (the last valid sample is the exact end point, padding repeats it); w: [N, S]
    Bezier parameters of the samples; n_valid: [N] valid samples; length: [N] arc length (m);
    taylor: [n+1, 2, N * S] the curve about each sample, coefficient-major so that a batch's gather
    is contiguous per coefficient: path r's sample s has B(w + u) = sum_j taylor[j, :, r * S + s] u^j
    (m per unit of w^j; exact, zero past the path's own degree). px_pad, py_pad: [N * (pad + S +
    pad_after)] the sample rows end to end, each preceded by `pad` copies of its first sample and
    followed by `pad_after` more copies of its end point: the samples clip(s, 0, last) for any s in
    [-pad, S - 1 + pad_after] read as one run of memory, so a search window is a view, not a gather.
    px_coarse, py_coarse: px_pad and py_pad decimated by COARSE, phase by phase (padded to a multiple
    of COARSE with the last value): px_pad[t + COARSE k] = px_coarse[(t % COARSE) * M + t // COARSE + k]
    with M = len(px_coarse) // COARSE, so every COARSE-th sample from any t is one run of memory.
    line: for a table of straight paths (degree 1), [N, 5] each path's start, unit direction and
    length (ax, ay, tx, ty, L; m), computed once from P and length in the table's own arrays (as
    `line_rows` gives them); None for curves."""

    P: object
    px: object
    py: object
    w: object
    n_valid: object
    length: object
    taylor: object
    px_pad: object
    py_pad: object
    px_coarse: object
    py_coarse: object
    pad: int
    pad_after: int
    ds: float = DS
    line: object = None

    @cached_property
    def row0(self) -> "PathRow":
        """Path 0 in plain Python numbers (made once per table), for one fish on floats."""
        n = int(self.n_valid[0])
        px, py, w = (np.asarray(a[0][:n], dtype=np.float64) for a in (self.px, self.py, self.w))
        t = np.asarray(self.taylor[:, :, :n], dtype=np.float64)  # path 0's samples come first
        taylor = (t[:, 0] + 1j * t[:, 1]).T.tolist()
        line = None if self.line is None else tuple(np.asarray(self.line[0], dtype=np.float64).tolist())
        return PathRow(line, px, py, px.tolist(), py.tolist(), w.tolist(), taylor, n - 1, float(self.length[0]))

    def row(self, r: int) -> "PathRow":
        """Path r for one fish on floats: `row0` for path 0; any other path read in place from the
        table's own arrays (numpy), its single samples and Taylor coefficients converted as they are
        read (a table of many paths keeps no per-path lists: 256 curves' would take some 250 MB).
        Made once per path and kept (views: a few small objects each), as an observation asks for
        its path more than once."""
        if r == 0:
            return self.row0
        row = self._rows.get(r)
        if row is None:
            n, S = int(self.n_valid[r]), self.n_samples
            line = None if self.line is None else tuple(np.asarray(self.line[r], dtype=np.float64).tolist())
            px, py = self.px[r, :n], self.py[r, :n]
            row = self._rows[r] = PathRow(line, px, py, _Floats(px), _Floats(py), _Floats(self.w[r, :n]),
                                          _TaylorAt(self.taylor, r * S), n - 1, float(self.length[r]))
        return row

    @cached_property
    def _rows(self) -> dict:
        """The rows `row` has made, by path."""
        return {}

    @property
    def n_paths(self) -> int:
        return int(self.P.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.px.shape[1])

    def to(self, xp, device=None, dtype=None) -> "PathTable":
        """The same table as arrays of namespace xp (numpy or array_api_compat.torch), reals in
        dtype (default float64)."""
        kw = {} if device is None else {"device": device}
        real = xp.float64 if dtype is None else dtype
        P, length = xp.asarray(self.P, dtype=real, **kw), xp.asarray(self.length, dtype=real, **kw)
        return replace(
            self,
            P=P,
            px=xp.asarray(self.px, dtype=real, **kw),
            py=xp.asarray(self.py, dtype=real, **kw),
            w=xp.asarray(self.w, dtype=real, **kw),
            n_valid=xp.asarray(self.n_valid, dtype=xp.int64, **kw),
            length=length,
            taylor=xp.asarray(self.taylor, dtype=real, **kw),
            px_pad=xp.asarray(self.px_pad, dtype=real, **kw),
            py_pad=xp.asarray(self.py_pad, dtype=real, **kw),
            px_coarse=xp.asarray(self.px_coarse, dtype=real, **kw),
            py_coarse=xp.asarray(self.py_coarse, dtype=real, **kw),
            line=line_rows(P, length, xp),
        )


@dataclass(frozen=True)
class PathRow:
    """One path of a PathTable for one fish's observation on plain floats: line the table's `line` row
    (ax, ay, tx, ty, L) as floats for a straight path (None for a curve), the valid samples as numpy
    arrays (px, py: window searches) and as sequences of floats (px_list, py_list, w_list: single
    samples), taylor the Taylor coefficients of each valid sample as complex numbers x + iy (a
    `bezier.LocalCurve` on floats), `last` the index of the last valid sample, `length` the arc
    length (m). Path 0's (`row0`)
    are lists, made once; another path's (`PathTable.row`) convert each sample as it is read."""

    line: tuple | None
    px: np.ndarray
    py: np.ndarray
    px_list: object
    py_list: object
    w_list: object
    taylor: object
    last: int
    length: float


class _Floats:
    """A numpy row read one sample at a time as Python floats (a `PathRow`'s lists, for a path other
    than path 0)."""

    __slots__ = ("a",)

    def __init__(self, a):
        self.a = a

    def __getitem__(self, i: int) -> float:
        return float(self.a[i])


class _TaylorAt:
    """The Taylor coefficients of path samples as lists of complex numbers x + iy (a `PathRow`'s
    taylor), read from a table's coefficient-major array at offset + sample."""

    __slots__ = ("taylor", "offset")

    def __init__(self, taylor, offset: int):
        self.taylor, self.offset = taylor, offset

    def __getitem__(self, i: int) -> list:
        c = np.asarray(self.taylor[:, :, self.offset + i], dtype=np.float64)
        return (c[:, 0] + 1j * c[:, 1]).tolist()


def arc_length_table(P: np.ndarray, n_fine: int) -> tuple[np.ndarray, np.ndarray]:
    """(w, cumulative arc length in m) on n_fine uniform w samples, by the chord polygon."""
    w = np.linspace(0.0, 1.0, n_fine)
    (B,) = evaluate(P, w)
    seg = np.hypot(np.diff(B[:, 0]), np.diff(B[:, 1]))
    return w, np.concatenate([[0.0], np.cumsum(seg)])


def taylor_coefficients(P: np.ndarray, w: np.ndarray, degree: int) -> np.ndarray:
    """[len(w), degree+1, 2]: the Taylor coefficients of the curve P ([m+1, 2], degree m <= degree)
    about each parameter w, B^(j)(w) / j! = C(m, j) sum_i b_{i,m-j}(w) (Delta^j P)_i, zero for j > m."""
    m = P.shape[0] - 1
    out = np.zeros((len(w), degree + 1, 2))
    for j in range(m + 1):
        (Bj,) = evaluate(np.diff(P, n=j, axis=0), w)  # the Bernstein sum of degree m - j
        out[:, j] = math.comb(m, j) * Bj
    return out


def build(control_points: list, ds: float = DS, n_samples: int | None = None) -> PathTable:
    """Sample each path of `control_points` (a list of [n_i+1, 2] arrays, metres) at arc length
    spacing ds (m). n_samples pads every path to that many samples (default: the longest)."""
    if not control_points:
        raise ValueError("no paths given")
    curves = [np.asarray(c, dtype=np.float64) for c in control_points]
    for c in curves:
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2 or not np.all(np.isfinite(c)):
            raise ValueError("a path needs at least 2 finite control points [x, y]")
    degree = max(c.shape[0] - 1 for c in curves)
    P = np.stack([elevate(c, degree) for c in curves])
    tables = []
    for c in curves:
        poly = np.sum(np.hypot(*np.diff(c, axis=0).T))  # control polygon bounds the arc length
        w_f, s_f = arc_length_table(c, max(2001, int(40 * poly / ds)))
        L = s_f[-1]
        if L < 2 * ds:
            raise ValueError(f"path too short ({L:.4f} m)")
        n = int(math.ceil(L / ds)) + 1
        s = np.minimum(np.arange(n) * ds, L)
        w = np.interp(s, s_f, w_f)
        w[-1] = 1.0
        (B,) = evaluate(c, w)
        tables.append((B, w, L, c))
    S = max(len(t[1]) for t in tables) if n_samples is None else n_samples
    if S < max(len(t[1]) for t in tables):
        raise ValueError(f"n_samples={S} is too few for the longest path")
    px = np.empty((len(curves), S))
    py = np.empty((len(curves), S))
    ws = np.ones((len(curves), S))
    taylor = np.empty((degree + 1, 2, len(curves) * S))
    for i, (B, w, _, c) in enumerate(tables):
        n = len(w)
        px[i, :n], py[i, :n], ws[i, :n] = B[:, 0], B[:, 1], w
        px[i, n:], py[i, n:] = B[-1, 0], B[-1, 1]
        taylor[:, :, i * S:(i + 1) * S] = taylor_coefficients(c, ws[i], degree).transpose(1, 2, 0)
    n_valid = np.array([len(t[1]) for t in tables], dtype=np.int64)
    length = np.array([t[2] for t in tables])
    pad, pad_after = int(math.ceil(PAD_BEHIND / ds)), int(math.ceil(PAD_AHEAD / ds))
    px_pad, py_pad = (np.concatenate([np.repeat(a[:, :1], pad, axis=1), a, np.repeat(a[:, -1:], pad_after, axis=1)],
                                     axis=1).reshape(-1) for a in (px, py))
    px_coarse, py_coarse = (decimate(a, COARSE) for a in (px_pad, py_pad))
    return PathTable(P, px, py, ws, n_valid, length, taylor, px_pad, py_pad, px_coarse, py_coarse, pad, pad_after, ds,
                     line_rows(P, length, np))


def line_rows(P, length, xp):
    """[N, 5] (ax, ay, tx, ty, L) of straight paths P [N, 2, 2] of arc lengths length [N] (m): each
    one's start, unit direction and length, the closed forms' constants (`PathTable.line`); None
    when the paths are curves (more than 2 control points)."""
    if P.shape[-2] != 2:
        return None
    ax, ay = P[:, 0, 0], P[:, 0, 1]
    return xp.stack([ax, ay, (P[:, 1, 0] - ax) / length, (P[:, 1, 1] - ay) / length, length], axis=-1)


def decimate(a: np.ndarray, stride: int) -> np.ndarray:
    """The 1-D array a as its `stride` phases one after the other (a[0::stride], a[1::stride], ...),
    each padded with a's last value to ceil(len(a) / stride) values."""
    m = -(-len(a) // stride)
    a = np.concatenate([a, np.repeat(a[-1:], m * stride - len(a))])
    return a.reshape(m, stride).T.reshape(-1)
