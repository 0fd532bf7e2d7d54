"""Path files: the control points of one Bezier curve, in metres in the tank frame.

JSON, either `{"control_points": [[x, y], ...]}` (other keys ignored) or a bare list
`[[x, y], ...]`; at least 2 points.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from koi.services.jsonfile import read_json


class PathFileError(ValueError):
    """A path file that cannot be used; the text names the file and the problem."""


def load(path: str | Path) -> np.ndarray:
    """Control points [n+1, 2] from a path file."""
    body = read_json(path, PathFileError)
    pts = body.get("control_points") if isinstance(body, dict) else body
    if not isinstance(pts, list) or len(pts) < 2:
        raise PathFileError(f"{path}: expected control_points, a list of at least 2 [x, y] points")
    for i, p in enumerate(pts):
        if not (isinstance(p, list) and len(p) == 2 and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)):
            raise PathFileError(f"{path}: control_points[{i}] is not [x, y] with finite numbers")
    return np.asarray(pts, dtype=np.float64)
