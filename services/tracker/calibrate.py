"""`koi tracker calibrate --image FRAME.png (or --source S) [--corners "u,v u,v u,v u,v" | --aruco LAYOUT.json] --out cal.json`

With `--corners` (the image points of the tank's inner corners in the order tank (0, 0), (3, 0),
(3, 2), (0, 2)) it uses them. Without, it finds the tank's outline itself: the pale floor against
the darker walls (Otsu's threshold), the largest four-sided outline, then sub-pixel edge points
along each side (where the brightness across the side crosses halfway between the floor and the
wall next to it). A lens's distortion bends the sides: the radial distortion (k1, k2) that makes
them straightest is estimated (plumb-line: one view sees k / f^2 only, so the focal length is
taken as the image's width and the principal point its centre; the homography takes the rest)
and kept when it straightens them clearly (`--no-distortion`: never). Each side is then a line
through its undistorted points and the corners are where the lines meet. Tank (0, 0) is the
outline corner nearest the image's bottom-left with x along the longer side (a tank seen upright
starts at the bottom-right: the frame stays right-handed); `--rotate180` starts from the opposite
corner.

With `--aruco LAYOUT.json` (ArUco markers lying at known places on the floor, `{"dictionary":
"DICT_4X4_50", "markers": {"<id>": [x, y], ...}}`, their centres in tank metres; `koi tracker
render --aruco` draws such a floor and writes its layout) the homography is the least-squares fit
to the markers' centres (four at least; no lens distortion) and the corners follow from it.

It prints the corners, the error at the corners through the homography and: for a found
outline the distortion and the RMS distance of the outline's edge points from its fitted sides;
for ArUco markers the RMS distance at the markers and, with five or more, each marker's error
predicted from the others.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import NamedTuple

import cv2
import numpy as np

from koi.services.helpfmt import HelpFormatter
from koi.services.tracker.calibration import (Calibration, CalibrationError, distort_points, order_outline, radial_lens,
                                              undistort_points)


class OutlineError(RuntimeError):
    pass


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker calibrate",
                                 description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", metavar="FRAME.png", help="a frame of the empty (or nearly empty) tank")
    src.add_argument("--source", metavar="S", help="grab one frame from a camera, file or stream")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--corners", metavar='"u,v u,v u,v u,v"', help="the tank's inner corners in pixels, in the order "
                    "tank (0, 0), (3, 0), (3, 2), (0, 2)")
    how.add_argument("--aruco", metavar="LAYOUT.json",
                    help="calibrate from ArUco markers lying at known tank places instead of the outline: "
                         '{"dictionary": "DICT_4X4_50", "markers": {"<id>": [x, y], ...}} (marker centres, m; >= 4)')
    ap.add_argument("--no-distortion", action="store_true",
                    help="do not estimate the lens distortion from the outline's curvature")
    ap.add_argument("--rotate180", action="store_true", help="put tank (0, 0) at the opposite corner")
    ap.add_argument("--cog-behind-head-marker", type=float, default=0.12, metavar="M",
                    help="the centre of gravity's distance behind the head marker, m")
    ap.add_argument("--out", required=True, metavar="cal.json")
    return ap


def parse_corners(text: str) -> np.ndarray:
    try:
        pts = [tuple(float(v) for v in p.split(",")) for p in text.split()]
    except ValueError:
        pts = []
    if len(pts) != 4 or any(len(p) != 2 or not all(math.isfinite(v) for v in p) for p in pts):
        raise ValueError(f"--corners needs four points \"u,v u,v u,v u,v\", got {text!r}")
    return np.array(pts)


def find_outline(frame, distortion: bool = True) -> "Outline":
    """The tank's outline: its four corners (px, unordered), the lens distortion the curvature of
    its sides shows (or None), and the RMS distance (px) of the sides' edge points from straight
    lines, without and with that distortion taken out."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    grey = cv2.GaussianBlur(grey, (0, 0), 2.0)
    _, mask = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise OutlineError("no bright region in the image: is it a frame of the tank?")
    c = max(contours, key=cv2.contourArea)
    h, w = grey.shape
    if cv2.contourArea(c) < 0.1 * w * h:
        raise OutlineError("the largest bright region is under a tenth of the image: no tank outline found")
    peri = cv2.arcLength(c, True)
    quad = None
    for eps in np.linspace(0.005, 0.06, 23):
        approx = cv2.approxPolyDP(c, eps * peri, True)
        if len(approx) == 4 and cv2.isContourConvex(approx):
            quad = approx.reshape(4, 2).astype(np.float64)
            break
    if quad is None:
        raise OutlineError("the tank's outline is not four-sided here (pass --corners)")
    # each side: sub-pixel edge points, each where the grey profile across the side crosses
    # halfway between its own floor and wall levels (uneven light moves a global threshold, not a
    # local midpoint); twice, the second time across the first pass's sides
    g = grey.astype(np.float32)
    lens = None
    sides = [_chord(quad[i], quad[(i + 1) % 4]) for i in range(4)]
    for half in (40.0, 8.0):
        edges = [_edge_points(g, side, half) for side in sides]
        rms_straight = _straightness(edges)
        if distortion and half == 8.0:
            lens = _fit_lens(edges, (w, h), rms_straight)
        lines = [_line(undistort_points(e, lens)) for e in edges]
        corners_u = np.array([_meet(lines[i - 1], lines[i]) for i in range(4)])
        sides = [_lens_chord(lens, corners_u[i], corners_u[(i + 1) % 4]) for i in range(4)]
    rms = _straightness([undistort_points(e, lens) for e in edges])
    return Outline(distort_points(corners_u, lens), lens, rms_straight, rms)


class Outline(NamedTuple):
    corners_px: np.ndarray  # [4, 2], the camera's pixels, unordered
    distortion: dict | None  # {"K", "dist"}
    rms_straight_px: float  # the edge points' RMS distance from straight sides, px
    rms_px: float  # the same with the distortion taken out


def _chord(a, b):
    """A side as a function of f in [0, 1] to a pixel point, and its normal there."""
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]])
    return lambda f: (a + f * (b - a), n)


def _lens_chord(lens, a, b):
    """A side straight between undistorted points a and b, seen through the lens."""
    if lens is None:
        return _chord(a, b)

    def at(f):
        p = a + f * (b - a)
        q = distort_points(np.array([p, p + 1e-3 * (b - a) / np.linalg.norm(b - a)]), lens)
        d = (q[1] - q[0]) / np.linalg.norm(q[1] - q[0])
        return q[0], np.array([-d[1], d[0]])

    return at


def _edge_points(g, side, half: float) -> np.ndarray:
    """Sub-pixel edge points [n, 2] along a side, from profiles +-half px across it."""
    h, w = g.shape
    offs = np.arange(-half, half + 0.25, 0.25)
    edge = []
    for f in np.linspace(0.05, 0.95, 60):
        c0, n = side(f)
        pts = c0 + offs[:, None] * n
        inb = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
        if inb.sum() < 16:
            continue
        o, pts = offs[inb], pts[inb]
        prof = cv2.remap(g, pts[:, 0:1].astype(np.float32), pts[:, 1:2].astype(np.float32), cv2.INTER_LINEAR).ravel()
        lo, hi = np.percentile(prof, 10), np.percentile(prof, 90)
        if hi - lo < 10:
            continue
        mid = (lo + hi) / 2
        above = prof > mid
        k = np.flatnonzero(above[1:] != above[:-1])
        if len(k) == 0:
            continue
        j = k[np.argmin(np.abs(o[k]))]  # the crossing nearest the guess
        t = o[j] + (mid - prof[j]) / (prof[j + 1] - prof[j]) * (o[j + 1] - o[j])
        edge.append(c0 + t * n)
    if len(edge) < 10:
        raise OutlineError("a side of the outline has too few clear edge points")
    return np.array(edge)


def _line(pts):
    """The line (point, direction) through points [n, 2] (robust: Huber)."""
    vx, vy, x0, y0 = cv2.fitLine(pts.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    return np.array([x0, y0], dtype=np.float64), np.array([vx, vy], dtype=np.float64)


def _line_residuals(pts) -> np.ndarray:
    """Distances (px) of points [n, 2] from their total-least-squares line."""
    q = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    return q @ vt[1]


def _straightness(edges) -> float:
    return float(np.sqrt(np.mean(np.concatenate([_line_residuals(e) for e in edges]) ** 2)))


def _fit_lens(edges, size, rms_straight: float) -> dict | None:
    """The radial distortion (k1, k2; focal length the image's width, principal point its centre:
    only k / f^2 is seen in one view, and the homography takes the rest) that makes the sides
    straightest; None unless it straightens them clearly (RMS down by a third and 0.1 px)."""
    from scipy.optimize import least_squares

    def resid(k):
        lens = radial_lens(size, k[0], k[1])
        return np.concatenate([_line_residuals(undistort_points(e, lens)) for e in edges])

    fit = least_squares(resid, np.zeros(2), x_scale=[0.1, 0.1], loss="soft_l1", f_scale=1.0)
    lens = radial_lens(size, fit.x[0], fit.x[1])
    rms = _straightness([undistort_points(e, lens) for e in edges])
    if rms < 2 / 3 * rms_straight and rms_straight - rms > 0.1:
        return lens
    return None


def _meet(l1, l2) -> np.ndarray:
    (p, u), (q, v) = l1, l2
    t = np.linalg.solve(np.array([u, -v]).T, q - p)
    return p + t[0] * u


ARUCO_SIZE_DEFAULT = 0.12


def load_layout(path: str) -> tuple[int, dict[int, np.ndarray]]:
    """An ArUco layout file: {"dictionary": "DICT_4X4_50", "markers": {"<id>": [x, y], ...}}, the
    markers' centres in tank metres. Returns (OpenCV's dictionary id, {marker id: [x, y]})."""
    import json

    try:
        d = json.loads(open(path).read())
    except OSError as exc:
        raise ValueError(f"cannot read the ArUco layout {path!r}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"the ArUco layout {path!r} is not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(d, dict) or not isinstance(d.get("markers"), dict):
        raise ValueError(f"the ArUco layout {path!r} needs {{\"dictionary\": ..., \"markers\": {{\"<id>\": [x, y]}}}}")
    name = d.get("dictionary", "DICT_4X4_50")
    if not isinstance(name, str) or not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ValueError(f"the ArUco layout {path!r}: unknown dictionary {name!r} (e.g. DICT_4X4_50)")
    markers = {}
    for k, v in d["markers"].items():
        try:
            i, xy = int(k), np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"the ArUco layout {path!r}: marker {k!r} must be an integer id with [x, y] metres") from None
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"the ArUco layout {path!r}: marker {k!r} must be at [x, y] metres")
        markers[i] = xy
    if len(markers) < 4:
        raise ValueError(f"the ArUco layout {path!r} lists {len(markers)} markers: at least 4 are needed")
    return getattr(cv2.aruco, name), markers


def find_aruco(frame, dictionary: int, layout: dict[int, np.ndarray]):
    """The layout's markers in the frame: (ids found, their centres in px [n, 2], their tank
    places [n, 2]); ids not in the layout are ignored."""
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), cv2.aruco.DetectorParameters())
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    corners, ids, _ = det.detectMarkers(grey)
    found, px, xy = [], [], []
    for c, i in zip(corners, [] if ids is None else ids.ravel()):
        if int(i) in layout and int(i) not in found:
            found.append(int(i))
            px.append(c.reshape(4, 2).astype(np.float64).mean(0))
            xy.append(layout[int(i)])
    return found, np.array(px).reshape(-1, 2), np.array(xy).reshape(-1, 2)


def homography_from_points(px, xy) -> np.ndarray:
    """The least-squares homography (pixels -> m) through >= 4 point pairs."""
    H, _ = cv2.findHomography(px.astype(np.float64), xy.astype(np.float64), 0)
    if H is None:
        raise OutlineError("the markers do not define a homography (on a line?)")
    return H / H[2, 2]


def aruco_calibration(frame, layout_path: str, **kw):
    """A calibration from ArUco markers at known tank places: the homography fitted to their
    centres (no lens distortion), the corners through it. Returns (calibration, ids found, RMS
    at the markers in m, leave-one-out RMS in m or None with fewer than 5 markers)."""
    from koi.services.tracker.calibration import TANK_CORNERS, Calibration, apply_homography

    dictionary, layout = load_layout(layout_path)
    ids, px, xy = find_aruco(frame, dictionary, layout)
    if len(ids) < 4:
        raise OutlineError(f"found {len(ids)} of the layout's {len(layout)} ArUco markers (ids {sorted(ids)}): "
                           "at least 4 are needed")
    H = homography_from_points(px, xy)
    rms = float(np.sqrt(np.mean(np.sum((apply_homography(H, px) - xy) ** 2, 1))))
    loo = None
    if len(ids) >= 5:
        errs = []
        for j in range(len(ids)):
            keep = np.arange(len(ids)) != j
            Hj = homography_from_points(px[keep], xy[keep])
            errs.append(np.sum((apply_homography(Hj, px[j]) - xy[j]) ** 2))
        loo = float(np.sqrt(np.mean(errs)))
    size = (frame.shape[1], frame.shape[0])
    corners = apply_homography(np.linalg.inv(H), TANK_CORNERS)
    cal = Calibration(image_size=size, corners_px=corners, homography=H, **kw)
    return cal, ids, rms, loo


def main(argv=None) -> int:
    ap = parser()
    a = ap.parse_args(argv)
    if a.image:
        frame = cv2.imread(a.image)
        if frame is None:
            print(f"koi tracker calibrate: error: cannot read the image {a.image!r}", file=sys.stderr)
            return 2
    else:
        from koi.services.tracker.sources import Source, SourceError

        try:
            src = Source(a.source, realtime=False)
            frame, _ = src.read()
            src.close()
        except SourceError as exc:
            print(f"koi tracker calibrate: error: {exc}", file=sys.stderr)
            return 2
        if frame is None:
            print(f"koi tracker calibrate: error: {a.source!r} gave no frame", file=sys.stderr)
            return 2
    size = (frame.shape[1], frame.shape[0])
    kw = {"cog_behind_head_marker_m": a.cog_behind_head_marker}
    outline = aruco = None
    try:
        if a.corners:
            corners = parse_corners(a.corners)
            if a.rotate180:
                corners = np.roll(corners, 2, axis=0)
            cal = Calibration.from_corners(corners, size, **kw)
        elif a.aruco:
            cal, ids, rms, loo = aruco = aruco_calibration(frame, a.aruco, **kw)
            cal = Calibration.from_dict(cal.to_dict(), "the ArUco calibration")  # the file's own checks
        else:
            outline = find_outline(frame, distortion=not a.no_distortion)
            corners = order_outline(outline.corners_px, a.rotate180)
            cal = Calibration.from_corners(corners, size, distortion=outline.distortion, **kw)
    except (ValueError, OutlineError, CalibrationError) as exc:
        print(f"koi tracker calibrate: error: {exc}", file=sys.stderr)
        return 2
    cal.save(a.out)
    mm = cal.metres_per_pixel() * 1000
    names = ("(0, 0)", "(3, 0)", "(3, 2)", "(0, 2)")
    print("corners (px): " + "  ".join(f"tank {n} at {u:.1f},{v:.1f}" for n, (u, v) in zip(names, cal.corners_px)))
    print(f"error at the corners through the homography: {cal.corner_error_m() * 1000:.3f} mm")
    if outline is not None:
        if outline.distortion is not None:
            k1, k2 = outline.distortion["dist"][:2]
            print(f"lens distortion estimated from the outline's curvature: k1 {k1:.5f}, k2 {k2:.5f} (focal length "
                  f"taken as the image's width, {size[0]} px); the sides' edge points lie {outline.rms_straight_px:.2f} px "
                  f"RMS from straight lines as seen, {outline.rms_px:.2f} px with it taken out")
        else:
            print("lens distortion: not estimated (--no-distortion)" if a.no_distortion else
                  "lens distortion: none found (taking it out does not straighten the sides clearly)")
        print(f"outline found: RMS distance of its edge points from the fitted sides {outline.rms_px:.2f} px "
              f"({outline.rms_px * mm:.1f} mm)")
    if aruco is not None:
        _, ids, rms, loo = aruco
        print(f"ArUco markers found: {len(ids)} (ids {' '.join(map(str, sorted(ids)))}); RMS distance at the markers "
              f"through the fitted homography {rms * 1000:.2f} mm" +
              ("" if loo is None else f", each marker predicted from the others {loo * 1000:.2f} mm RMS"))
    print(f"scale {mm:.2f} mm per pixel at the tank's centre; written {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
