"""Bezier curves of any degree (eq. 3, with the paper's `(1-t)` read as `(1-w)`).

B(w) = sum_i P_i C(n, i) (1-w)^(n-i) w^i, w in [0, 1]. Written against an array namespace and
batched: control points P shaped [..., n+1, 2], parameters w shaped [...]. Positions in metres.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from array_api_compat import device

from koi.services.arrays import array_namespace


SMALL = 4096
"""Below this many basis values the basis is computed with one elementwise power (fewest array
operations: a batch of a few fish is bound by per-operation overhead); above it by repeated
products (an elementwise pow with an array exponent is several times slower per element)."""


def _powers(w, n: int, xp) -> list:
    """[w^0, w^1, ..., w^n] by repeated products."""
    out = [xp.ones_like(w)]
    for _ in range(n):
        out.append(out[-1] * w)
    return out


_CONSTANTS: dict = {}


def _constants(n: int, w, xp):
    """(C(n, i), i) for i = 0..n in w's dtype and on its device, made once per kind of array."""
    key = (n, w.dtype, None if xp is np else str(device(w)))
    c = _CONSTANTS.get(key)
    if c is None:
        dev = device(w)
        c = _CONSTANTS[key] = (xp.asarray(_binomials(n), dtype=w.dtype, device=dev),
                               xp.arange(n + 1, dtype=w.dtype, device=dev))
    return c


def _bernstein(w, n: int, xp):
    """Bernstein basis b_{i,n}(w), shaped [..., n+1]."""
    coeff, i = _constants(n, w, xp)
    if math.prod(w.shape) * (n + 1) < SMALL:
        w_ = w[..., None]
        return coeff * w_**i * (1.0 - w_) ** (n - i)
    a, b = _powers(w, n, xp), _powers(1.0 - w, n, xp)
    return coeff * xp.stack([a[j] * b[n - j] for j in range(n + 1)], axis=-1)


@functools.cache
def _binomials(m: int) -> tuple[int, ...]:
    return tuple(math.comb(m, i) for i in range(m + 1))


def evaluate(P, w, derivatives: int = 0):
    """B(w) and, on request, B'(w) and B''(w) (per unit of w), each shaped [..., 2].

    P: [..., n+1, 2]; w: [...] in [0, 1]. Returns a tuple of 1 + derivatives arrays.
    """
    xp = array_namespace(P, w)
    n = P.shape[-2] - 1
    out = [_combine(_bernstein(w, n, xp), P, xp)]
    if derivatives >= 1:
        if n >= 1:
            dP = n * (P[..., 1:, :] - P[..., :-1, :])
            out.append(_combine(_bernstein(w, n - 1, xp), dP, xp))
        else:
            out.append(xp.zeros_like(out[0]))
    if derivatives >= 2:
        if n >= 2:
            ddP = n * (n - 1) * (P[..., 2:, :] - 2.0 * P[..., 1:-1, :] + P[..., :-2, :])
            out.append(_combine(_bernstein(w, n - 2, xp), ddP, xp))
        else:
            out.append(xp.zeros_like(out[0]))
    return tuple(out)


def _combine(basis, P, xp):
    """sum_i basis[..., i] P[..., i, :]: [..., 2]. One curve (P [n+1, 2], a path table's build:
    10^4 parameters) is one matrix product, 40 x faster than the elementwise products and sum a
    batch of curves (P [..., n+1, 2]) takes."""
    if P.ndim == 2:
        return basis @ P
    return xp.sum(basis[..., None] * P, axis=-2)


class LocalCurve:
    """Curves, each written about a parameter of its own: B(w0 + u) = sum_j c[j] u^j, c the Taylor
    coefficients (m per unit of w^j; `path.PathTable.taylor`). A batch of N: c [n+1, 2, N]
    (coefficient-major: the batch's arithmetic runs along N), w0 [N]; one fish on plain floats: c a
    list of n+1 complex numbers x + iy, w0 a float."""

    __slots__ = ("c", "w0")

    def __init__(self, c, w0):
        self.c, self.w0 = c, w0


def _xy(B):
    """A point or vector of `evaluate_local` as its (x, y) pair: the rows of [2, N], or the parts of x + iy."""
    return (B.real, B.imag) if type(B) is complex else (B[0], B[1])


def evaluate_local(curve: LocalCurve, w, derivatives: int = 0):
    """`evaluate` on a LocalCurve, as (x, y) pairs: B, B', B'' at w ([N], or a float for one fish)
    by Horner's rule in u = w - w0: the same polynomial as the Bernstein sum, in elementwise
    operations only (a batch pays a few per degree and a compiler fuses them); on complex numbers
    for one fish, where a complex times a real u is exact per part, so each coordinate gets the
    batch's real arithmetic."""
    c = curve.c
    n = len(c) - 1
    if w is curve.w0 and n >= derivatives:  # at w0 itself (u = 0): Horner's rule would return these very numbers
        if derivatives == 0:
            return (_xy(c[0]),)
        return (_xy(c[0]), _xy(c[1])) if derivatives == 1 else (_xy(c[0]), _xy(c[1]), _xy(c[2] * 2))
    u = w - curve.w0
    p = c[n]
    if derivatives == 0 or n == 0:
        for j in range(n - 1, -1, -1):
            p = p * u + c[j]
        return (_xy(p),) + (_xy(0.0 * p),) * derivatives
    # B' and B''/2 by the same rule, their first terms peeled off (no test per term): d1 starts at
    # c[n] after one term, d2 at c[n] after two
    d1, p = p, p * u + c[n - 1]
    if derivatives == 1:
        for j in range(n - 2, -1, -1):
            d1, p = d1 * u + p, p * u + c[j]
        return _xy(p), _xy(d1)
    if n == 1:
        return _xy(p), _xy(d1), _xy(0.0 * p)
    d2, d1, p = d1, d1 * u + p, p * u + c[n - 2]
    for j in range(n - 3, -1, -1):
        d2, d1, p = d2 * u + d1, d1 * u + p, p * u + c[j]
    return _xy(p), _xy(d1), _xy(2.0 * d2)


def elevate(P: np.ndarray, degree: int) -> np.ndarray:
    """The same curve with control points of a higher degree (exact degree elevation).

    Lets curves of different degrees share one batch array. P: [n+1, 2] numpy.
    """
    P = np.asarray(P, dtype=np.float64)
    n = P.shape[0] - 1
    if degree < n:
        raise ValueError(f"cannot lower a degree-{n} curve to degree {degree}")
    while n < degree:
        i = np.arange(1, n + 1)[:, None] / (n + 1)
        inner = i * P[:-1] + (1 - i) * P[1:]
        P = np.concatenate([P[:1], inner, P[-1:]], axis=0)
        n += 1
    return P


def curvature(P: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Signed curvature kappa(w) in 1/m (positive turning left, i.e. counter-clockwise)."""
    _, d1, d2 = evaluate(np.asarray(P, dtype=np.float64), np.asarray(w, dtype=np.float64), 2)
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    speed = np.hypot(d1[..., 0], d1[..., 1])
    return cross / np.maximum(speed, 1e-12) ** 3
