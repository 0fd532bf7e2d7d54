"""The rule for a path that comes over the bus: small enough to cost bounded work.

Guidance builds a table of samples every 1 cm along a path (`path.build`), so an unbounded path
from the bus (a 2-point line 1e5 m long, 10,000 control points) would cost gigabytes and seconds.
A bus path has at most 32 control points, every one inside the tank with 0.5 m to spare
([-0.5, 3.5] x [-0.5, 2.5] m), and at most 20 m of curve; checking that costs microseconds. (The
trainer's 30 m line is not a bus path: it never leaves the trainer.)
"""

from __future__ import annotations

import math

import numpy as np

from koi.services.guidance.bezier import evaluate
from koi.services.guidance.path import PathTable, build

MAX_CONTROL_POINTS = 32
X_RANGE = (-0.5, 3.5)
"""Allowed x of a control point, m (the 3 m tank with 0.5 m to spare)."""
Y_RANGE = (-0.5, 2.5)
"""Allowed y of a control point, m (the 2 m tank with 0.5 m to spare)."""
MAX_LENGTH_M = 20.0
_LENGTH_SAMPLES = 257


class BusPathError(ValueError):
    """A path guidance refuses; the text says which bound it breaks."""


def check(control_points) -> np.ndarray:
    """The control points as a float array [n+1, 2] if they make an acceptable bus path; raises
    BusPathError naming the broken bound. Cheap: bounds first, then the curve's length from 257
    samples (a lower bound of the true length, within 0.1 % for the curves of the tank)."""
    try:
        n = len(control_points)
    except TypeError:
        raise BusPathError("control_points is not a list") from None
    if n < 2:
        raise BusPathError(f"a path needs at least 2 control points, got {n}")
    if n > MAX_CONTROL_POINTS:
        raise BusPathError(f"{n} control points: a bus path has at most {MAX_CONTROL_POINTS}")
    try:
        P = np.asarray(control_points, dtype=np.float64)
    except (TypeError, ValueError):
        raise BusPathError("control_points must be [[x, y], ...] numbers") from None
    if P.shape != (n, 2) or not np.all(np.isfinite(P)):
        raise BusPathError("control_points must be [[x, y], ...] finite numbers")
    (xlo, xhi), (ylo, yhi) = X_RANGE, Y_RANGE
    if P[:, 0].min() < xlo or P[:, 0].max() > xhi or P[:, 1].min() < ylo or P[:, 1].max() > yhi:
        raise BusPathError(f"a control point lies outside [{xlo}, {xhi}] x [{ylo}, {yhi}] m (the tank with 0.5 m "
                           f"to spare)")
    (B,) = evaluate(P, np.linspace(0.0, 1.0, _LENGTH_SAMPLES))
    length = float(np.sum(np.hypot(*np.diff(B, axis=0).T)))
    if not math.isfinite(length) or length > MAX_LENGTH_M:
        raise BusPathError(f"the curve is {length:.1f} m long: a bus path has at most {MAX_LENGTH_M:g} m")
    return P


def table(control_points) -> PathTable:
    """The path table of an acceptable bus path (guidance's whole rule: the bounds, then the
    table's own checks, such as a path too short); raises BusPathError."""
    P = check(control_points)
    try:
        return build([P])
    except (ValueError, ArithmeticError, MemoryError) as exc:
        raise BusPathError(str(exc)) from None
