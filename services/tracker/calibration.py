"""The camera's calibration file: image pixels <-> tank metres, and the markers' colours.

    {"schema": 1, "image_size": [w, h], "corners_px": [[u, v] x 4], "homography": [[...] x 3],
     "distortion": null | {"K": [[...] x 3], "dist": [...]},
     "markers": {"head": {"hsv_lo": [h, s, v], "hsv_hi": [h, s, v]}, "tail": {...}},
     "cog_behind_head_marker_m": 0.12, "head_marker_behind_nose_m": 0.025}

`corners_px` are the image points of the tank's inner corners (the camera's own pixels) in the
order tank (0, 0), (3, 0), (3, 2), (0, 2); `distortion` is OpenCV's camera matrix and distortion
coefficients (`cv2.undistortPoints` with P = K gives the undistorted pixels); `homography` takes
undistorted pixels (u right, v down) to tank metres (x along
the long side, y up: the image's v runs down, the tank's y up, and the homography carries the
flip). HSV ranges are OpenCV's (H 0-179, S and V 0-255); a range whose `hsv_lo` H is above its
`hsv_hi` H wraps through 0 (red). The fish's position is the point `cog_behind_head_marker_m`
behind the head marker on the head's axis: the robot's centre of gravity, in its rigid head
where the battery and electronics are. `head_marker_behind_nose_m` (optional, default 0.025)
places the head marker behind the nose: marker-less mode finds the nose and puts the centre of
gravity their sum behind it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from koi.services.guidance.curves import TANK

SCHEMA = 1
TANK_CORNERS = np.array([[0.0, 0.0], [TANK[0], 0.0], [TANK[0], TANK[1]], [0.0, TANK[1]]])
"""The tank's inner corners (m) in the calibration's order."""

DEFAULT_MARKERS = {
    "head": {"hsv_lo": [170, 120, 90], "hsv_hi": [8, 255, 255]},  # red (wraps through H = 0)
    "tail": {"hsv_lo": [20, 120, 120], "hsv_hi": [35, 255, 255]},  # yellow
}


class CalibrationError(ValueError):
    """A calibration that cannot be used; the text names the file and the problem."""


def homography_from_corners(corners_px) -> np.ndarray:
    """The 3 x 3 homography from pixels to tank metres that takes the four corners (tank (0, 0),
    (3, 0), (3, 2), (0, 2)) exactly to the tank's corners (the 8 x 8 linear system, in float64)."""
    src = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    A, b = np.zeros((8, 8)), np.zeros(8)
    for i, ((u, v), (x, y)) in enumerate(zip(src, TANK_CORNERS)):
        A[2 * i] = [u, v, 1, 0, 0, 0, -u * x, -v * x]
        A[2 * i + 1] = [0, 0, 0, u, v, 1, -u * y, -v * y]
        b[2 * i], b[2 * i + 1] = x, y
    if abs(np.linalg.det(A)) < 1e-12 or np.linalg.cond(A) > 1e14:
        raise CalibrationError("the four corners do not define a homography (three of them on a line?)")
    return np.append(np.linalg.solve(A, b), 1.0).reshape(3, 3)


def radial_lens(size, k1: float, k2: float = 0.0) -> dict | None:
    """A lens as the calibration file holds it: focal length the image's width (px), principal
    point at the image's centre, radial distortion k1, k2 (negative k1: barrel); None for none."""
    if k1 == 0 and k2 == 0:
        return None
    w, h = size
    return {"K": [[float(w), 0.0, (w - 1) / 2], [0.0, float(w), (h - 1) / 2], [0.0, 0.0, 1.0]],
            "dist": [float(k1), float(k2), 0.0, 0.0, 0.0]}


def undistort_points(px, distortion: dict | None) -> np.ndarray:
    """Pixel points [..., 2] with the lens `distortion` ({"K", "dist"}) removed: OpenCV's
    undistortPoints with P = K, iterated to 1e-10 (unchanged without a distortion)."""
    px = np.asarray(px, dtype=np.float64)
    if distortion is None:
        return px
    import cv2

    K = np.asarray(distortion["K"], dtype=np.float64)
    d = np.asarray(distortion["dist"], dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    return cv2.undistortPoints(px.reshape(-1, 1, 2), K, d, R=np.eye(3), P=K, criteria=crit).reshape(px.shape)


def distort_points(px, distortion: dict | None) -> np.ndarray:
    """Undistorted pixel points [..., 2] through the lens `distortion` to the camera's own pixels
    (the inverse of `undistort_points`)."""
    px = np.asarray(px, dtype=np.float64)
    if distortion is None:
        return px
    import cv2

    K = np.asarray(distortion["K"], dtype=np.float64)
    d = np.asarray(distortion["dist"], dtype=np.float64)
    norm = (px.reshape(-1, 2) - K[:2, 2]) / np.diag(K)[:2]
    out, _ = cv2.projectPoints(np.concatenate([norm, np.ones((len(norm), 1))], 1), np.zeros(3), np.zeros(3), K, d)
    return out.reshape(px.shape)


def apply_homography(H, pts) -> np.ndarray:
    """Points [..., 2] through the homography H (projective division included)."""
    pts = np.asarray(pts, dtype=np.float64)
    p = pts @ np.asarray(H)[:, :2].T + np.asarray(H)[:, 2]
    return p[..., :2] / p[..., 2:3]


@dataclass
class Calibration:
    image_size: tuple[int, int]
    corners_px: np.ndarray  # [4, 2]
    homography: np.ndarray  # [3, 3], pixels -> m
    distortion: dict | None = None  # {"K": [3, 3], "dist": [k1, k2, p1, p2, (k3)]}
    markers: dict = field(default_factory=lambda: json.loads(json.dumps(DEFAULT_MARKERS)))
    cog_behind_head_marker_m: float = 0.12
    head_marker_behind_nose_m: float = 0.025
    source: str = ""

    @property
    def cog_behind_nose_m(self) -> float:
        """The centre of gravity's distance behind the nose on the head's axis, m (marker-less mode)."""
        return self.head_marker_behind_nose_m + self.cog_behind_head_marker_m

    # --- geometry ---------------------------------------------------------------------------------
    def undistort(self, px) -> np.ndarray:
        """Pixel points [..., 2] with the lens distortion removed (unchanged without one)."""
        return undistort_points(px, self.distortion)

    def to_tank(self, px) -> np.ndarray:
        """Pixels [..., 2] (u right, v down) -> tank metres [..., 2] (x, y up)."""
        return apply_homography(self.homography, self.undistort(px))

    def to_image(self, xy) -> np.ndarray:
        """Tank metres [..., 2] -> (undistorted) pixels [..., 2]."""
        return apply_homography(np.linalg.inv(self.homography), xy)

    def distort(self, px) -> np.ndarray:
        """Undistorted pixel points [..., 2] to the camera's own pixels (the lens distortion put
        back; unchanged without one): the inverse of `undistort`."""
        return distort_points(px, self.distortion)

    def to_pixels(self, xy) -> np.ndarray:
        """Tank metres [..., 2] -> the camera's pixels [..., 2] (lens distortion included)."""
        return self.distort(self.to_image(xy))

    def metres_per_pixel(self, xy=(TANK[0] / 2, TANK[1] / 2)) -> float:
        """The scale (m per pixel) near the tank point xy."""
        p = self.to_image(np.array([xy, (xy[0] + 0.01, xy[1]), (xy[0], xy[1] + 0.01)]))
        return 0.01 / float(np.mean([np.hypot(*(p[1] - p[0])), np.hypot(*(p[2] - p[0]))]))

    def corner_error_m(self) -> float:
        """Largest distance (m) between the corners through the homography and the tank's corners."""
        return float(np.max(np.hypot(*(self.to_tank(self.corners_px) - TANK_CORNERS).T)))

    # --- file -------------------------------------------------------------------------------------
    @classmethod
    def from_corners(cls, corners_px, image_size, distortion: dict | None = None, **kw) -> "Calibration":
        """From the corners' image points (the camera's own pixels: with a lens distortion the
        homography is solved from their undistorted places)."""
        corners = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
        cal = cls(image_size=(int(image_size[0]), int(image_size[1])), corners_px=corners, homography=np.eye(3),
                  distortion=distortion, **kw)
        cal.homography = homography_from_corners(cal.undistort(corners))
        return cal

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "image_size": list(self.image_size), "corners_px": self.corners_px.tolist(),
                "homography": self.homography.tolist(), "distortion": self.distortion, "markers": self.markers,
                "cog_behind_head_marker_m": self.cog_behind_head_marker_m,
                "head_marker_behind_nose_m": self.head_marker_behind_nose_m}

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path) -> "Calibration":
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read the calibration file: {exc.strerror or exc}") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_dict(d, str(path))

    @classmethod
    def from_dict(cls, d, where: str = "calibration") -> "Calibration":
        def fail(msg):
            raise CalibrationError(f"{where}: {msg}")

        def numbers(v, shape, name):
            try:
                a = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError):
                fail(f"{name} must be numbers of shape {shape}")
            if a.shape != shape or not np.all(np.isfinite(a)):
                fail(f"{name} must be finite numbers of shape {shape}, got {np.shape(v)}")
            return a

        if not isinstance(d, dict):
            fail("expected a JSON object")
        if d.get("schema") != SCHEMA:
            fail(f"schema must be {SCHEMA}, got {d.get('schema')!r}")
        known = {"schema", "image_size", "corners_px", "homography", "distortion", "markers", "cog_behind_head_marker_m",
                 "head_marker_behind_nose_m"}
        unknown = sorted(set(d) - known)
        if unknown:
            fail(f"unknown key(s) {', '.join(unknown)}")
        for k in ("image_size", "corners_px"):
            if k not in d:
                fail(f"missing {k}")
        size = numbers(d["image_size"], (2,), "image_size")
        if np.any(size < 1) or np.any(size != np.round(size)):
            fail("image_size must be two positive integers [w, h]")
        corners = numbers(d["corners_px"], (4, 2), "corners_px")
        if "homography" in d and d["homography"] is not None:
            H = numbers(d["homography"], (3, 3), "homography")
            if abs(np.linalg.det(H)) < 1e-15:
                fail("homography is singular")
        else:
            H = None
        dist = d.get("distortion")
        if dist is not None:
            if not isinstance(dist, dict) or set(dist) != {"K", "dist"}:
                fail("distortion must be null or {\"K\": 3 x 3, \"dist\": [k1, k2, p1, p2(, k3)]}")
            numbers(dist["K"], (3, 3), "distortion.K")
            if np.ndim(dist["dist"]) != 1 or len(dist["dist"]) not in (4, 5, 8):
                fail("distortion.dist must have 4, 5 or 8 coefficients")
            numbers(dist["dist"], (len(dist["dist"]),), "distortion.dist")
        markers = d.get("markers", DEFAULT_MARKERS)
        if not isinstance(markers, dict) or set(markers) != {"head", "tail"}:
            fail("markers must be {\"head\": {...}, \"tail\": {...}}")
        for name, m in markers.items():
            if not isinstance(m, dict) or set(m) != {"hsv_lo", "hsv_hi"}:
                fail(f"markers.{name} must be {{\"hsv_lo\": [h, s, v], \"hsv_hi\": [h, s, v]}}")
            for k in ("hsv_lo", "hsv_hi"):
                a = numbers(m[k], (3,), f"markers.{name}.{k}")
                if not (0 <= a[0] <= 179 and 0 <= a[1] <= 255 and 0 <= a[2] <= 255):
                    fail(f"markers.{name}.{k} must be OpenCV HSV: H 0-179, S and V 0-255")
        lengths = {}
        for k, default in (("cog_behind_head_marker_m", 0.12), ("head_marker_behind_nose_m", 0.025)):
            v = d.get(k, default)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not 0 <= v < 0.5:
                fail(f"{k} must be a number of metres in [0, 0.5)")
            lengths[k] = float(v)
        cal = cls(image_size=(int(size[0]), int(size[1])), corners_px=corners, homography=np.eye(3), distortion=dist,
                  markers=markers, **lengths, source=where)
        cal.homography = homography_from_corners(cal.undistort(corners)) if H is None else H / H[2, 2]
        err = cal.corner_error_m()
        if err > 0.05:
            fail(f"the homography puts the corners {err:.3f} m from the tank's corners: corners_px and homography disagree")
        return cal


def order_outline(quad_px, rotate180: bool = False) -> np.ndarray:
    """The four corners of the tank's outline [4, 2] in the calibration's order: tank (0, 0) is the
    corner nearest the image's bottom-left and x runs along the longer side from it, when the tank
    lies across the image; seen upright, (0, 0) is the bottom-right corner (a right-handed frame
    cannot start at the bottom-left and run up). `rotate180` starts from the opposite corner."""
    q = np.asarray(quad_px, dtype=np.float64).reshape(4, 2)
    c = q.mean(0)
    ang = np.arctan2(-(q[:, 1] - c[1]), q[:, 0] - c[0])  # counter-clockwise on screen (v down)
    q = q[np.argsort(ang)]
    # start at the corner nearest the image's bottom-left (smallest u, largest v)
    h = q[:, 1].max() + 1.0
    i0 = int(np.argmin(np.hypot(q[:, 0], h - q[:, 1])))
    q = np.roll(q, -i0, axis=0)
    # counter-clockwise as the camera sees it (the tank frame is right-handed, y to the left of
    # x): when the edge from the bottom-left to the next corner is the shorter one (a tank seen
    # upright), x starts at the bottom-right corner instead and runs up the longer side
    if np.hypot(*(q[1] - q[0])) < np.hypot(*(q[2] - q[1])):
        q = np.roll(q, -1, axis=0)
    if rotate180:
        q = np.roll(q, 2, axis=0)
    return q
