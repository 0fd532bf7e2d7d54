"""Seeded random Bezier curves the fish can follow in the 3 x 2 m tank.

The paper draws "random" control points without saying how; spread over the tank they give bends
far tighter than the fish can turn (its turning radius at full speed is about 0.5 m). Curves
here are drawn by rejection sampling, and every accepted curve satisfies, by construction or by
check:
- inside the tank: all control points lie in the tank shrunk by `margin`, so the whole curve does
  too (a Bezier curve lies in the convex hull of its control points);
- within the fish's turning ability: the curvature radius is at least `min_radius` everywhere
  (checked on dense samples);
- away from itself: two points more than `clearance_arc` apart along the curve are at least
  `clearance` apart in the plane (checked on samples every 5 cm);
- long enough to be a task: arc length at least `min_length`.
Control points come from a random walk (total length in `polygon`, turns bounded by
`turn` / sqrt(degree) per step), which makes such
curves likely; a draw that fails a check is thrown away and the next one drawn from the same
generator, so a seed always gives the same curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from koi.services.guidance.bezier import curvature, evaluate
from koi.services.guidance.path import arc_length_table

TANK = (3.0, 2.0)
"""Tank size (x along the 3 m side, y along the 2 m side), metres; origin at a corner."""


class CurveError(RuntimeError):
    """No curve satisfying the constraints was found within the attempt budget."""


@dataclass(frozen=True)
class CurveSpec:
    """Constraints on generated curves (metres)."""

    margin: float = 0.3  # distance kept from the tank walls
    min_radius: float = 0.7  # smallest radius of curvature
    clearance: float = 0.7  # distance between parts of the curve far apart along it
    clearance_arc: float = 1.5  # "far apart along it"
    min_length: float = 2.0
    polygon: tuple[float, float] = (2.4, 3.6)  # control-polygon length range (split evenly per step)
    turn: float = 2.0  # largest turn of the control polygon per step, rad, divided by sqrt(degree)
    attempts: int = 20000


def random_curve(rng: np.random.Generator, degree: int, spec: CurveSpec = CurveSpec(), tank=TANK) -> np.ndarray:
    """Control points [degree+1, 2] of a random curve meeting `spec` (see the module docstring).

    Each attempt takes degree + 4 uniform draws from rng (`_walk`) and leaves rng just past the
    accepted attempt's draws. Attempts are walked a block at a time on numpy's cos and sin and
    screened for the tank with a slack; the few inside are walked again one by one on math's
    (which numpy's may differ from in the last bit) and checked in order: the curve, and rng's
    state after it, are those of drawing and checking one attempt after another."""
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    lo = np.array([spec.margin, spec.margin])
    hi = np.array(tank) - spec.margin
    width = degree + 4
    tried = 0
    while tried < spec.attempts:
        block = min(ATTEMPT_BLOCK, spec.attempts - tried)
        before = rng.bit_generator.state
        u = rng.random((block, width))
        pts = _walk(u, lo, hi, degree, spec)
        near = np.all(pts >= lo - SCREEN_SLACK, axis=(1, 2)) & np.all(pts <= hi + SCREEN_SLACK, axis=(1, 2))
        for j in np.flatnonzero(near):
            P = _walk(u[j:j + 1], lo, hi, degree, spec, _MATH_COS, _MATH_SIN)[0]
            if np.all(P >= lo) and np.all(P <= hi) and acceptable(P, spec):
                rng.bit_generator.state = before
                rng.random((int(j) + 1) * width)  # rng just past this attempt's draws
                return P
        tried += block
    raise CurveError(f"no degree-{degree} curve met the constraints in {spec.attempts} attempts")


ATTEMPT_BLOCK = 1024
"""How many attempts `random_curve` draws and screens at once (about one in 900 is accepted)."""
SCREEN_SLACK = 1e-9
"""m: how far outside the tank a control point walked on numpy's cos and sin may lie and its
attempt still be walked again on math's (the two differ by a few 1e-16 m at most)."""
_MATH_COS, _MATH_SIN = (np.vectorize(f, otypes=[float]) for f in (math.cos, math.sin))


def _walk(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, degree: int, spec: CurveSpec, cos=np.cos,
          sin=np.sin) -> np.ndarray:
    """Control points [n, degree+1, 2] of attempts from their degree + 4 uniform draws each, u [n,
    degree + 4] in [0, 1): the start in the tank (2), the first heading (1), the polygon's length
    (1), the turns (degree). Each number is the one Generator.uniform makes from its draw (low +
    (high - low) * u) and the sums run in the walk's order, so on math's cos and sin this is the
    attempt that scalar uniform calls and a loop would build, bit for bit."""
    start = lo + (hi - lo) * u[:, 0:2]
    a, b = spec.polygon
    step = (a + (b - a) * u[:, 3]) / degree
    turn = spec.turn / math.sqrt(degree)
    heading = np.cumsum(np.concatenate([(-math.pi + (math.pi - -math.pi) * u[:, 2])[:, None],
                                        -turn + (turn - -turn) * u[:, 4:]], axis=1), axis=1)[:, 1:]
    moves = step[:, None, None] * np.stack([cos(heading), sin(heading)], axis=-1)
    return np.cumsum(np.concatenate([start[:, None, :], moves], axis=1), axis=1)


def acceptable(P: np.ndarray, spec: CurveSpec) -> bool:
    """Whether the curve meets the turning, clearance and length constraints of `spec`."""
    w, s = arc_length_table(P, 2001)
    if s[-1] < spec.min_length:
        return False
    if np.max(np.abs(curvature(P, w))) > 1.0 / spec.min_radius:
        return False
    ws = np.interp(np.arange(0.0, s[-1], 0.05), s, w)
    (B,) = evaluate(P, ws)
    ss = np.interp(ws, w, s)
    far = np.abs(ss[:, None] - ss[None, :]) > spec.clearance_arc
    dist = np.hypot(B[:, None, 0] - B[None, :, 0], B[:, None, 1] - B[None, :, 1])
    return not np.any(far & (dist < spec.clearance))


def line(tank=TANK, margin: float = 0.3) -> np.ndarray:
    """A straight line along the tank's middle, in +x: control points [2, 2]."""
    return np.array([[margin, tank[1] / 2], [tank[0] - margin, tank[1] / 2]])


START_OFFSET = (0.02, 0.15)
"""Range of the start's distance to the right of the path's start point, metres."""
START_HEADING = (-math.pi / 8, math.pi / 8)
"""Range of the start heading relative to the path's tangent at its start, rad."""


def start_near(rng: np.random.Generator, P: np.ndarray, offset=START_OFFSET, heading=START_HEADING,
               either_side: bool = False):
    """A start pose (x, y, yaw) near the curve's start point: the offset (m) is drawn uniformly
    from `offset` along the right normal (either_side: then put on the left with probability 1/2),
    the heading (rad, relative to the tangent) uniformly from `heading`."""
    B, dB = evaluate(np.asarray(P, dtype=np.float64), np.array(0.0), 1)
    theta = math.atan2(dB[1], dB[0])
    off = rng.uniform(*offset)
    if either_side and rng.uniform() < 0.5:
        off = -off
    x = B[0] + off * math.sin(theta)
    y = B[1] - off * math.cos(theta)
    return float(x), float(y), float(theta + rng.uniform(*heading))


CURVE_KINDS = ("line", "bezier6", "bezier8", "bezier10", "paper")
"""Curve choices of `koi up --curve`: a line, one degree, or `paper` (degrees 6, 10, 8 in turn, as in Table 2)."""


def degree_of(kind: str, episode: int) -> int:
    """Bezier degree of episode `episode` for a curve kind."""
    if kind == "line":
        return 1
    if kind == "paper":
        return (6, 10, 8)[episode % 3]
    if kind.startswith("bezier") and kind[6:].isdigit():
        return int(kind[6:])
    raise ValueError(f"unknown curve kind {kind!r}; choose from {', '.join(CURVE_KINDS)}")


def episode_curve(kind: str, seed: int, episode: int, spec: CurveSpec = CurveSpec()):
    """(control points, start pose) of episode `episode` under `seed`: the same seed and episode
    always give the same curve and start."""
    rng = np.random.default_rng([seed, episode])
    degree = degree_of(kind, episode)
    P = line() if degree == 1 else random_curve(rng, degree, spec)
    return P, start_near(rng, P)
