"""Angle arithmetic shared by the sim, guidance and the policies (one module below them all, so
that a pose's way through guidance never climbs into the sim). Written against an array
namespace: numpy, torch and plain floats alike."""

from __future__ import annotations

import math

from koi.services.arrays import array_namespace


def wrap_angle(a):
    """Wrap radians to (-pi, pi] (proto/README.md: headings and relative angles)."""
    if isinstance(a, (int, float)):
        w = math.remainder(a, 2.0 * math.pi)  # in [-pi, pi]
        return math.pi if w == -math.pi else w
    xp = array_namespace(a)
    w = xp.remainder(a + math.pi, 2.0 * math.pi) - math.pi
    return xp.where(w == -math.pi, xp.full_like(w, math.pi), w)
