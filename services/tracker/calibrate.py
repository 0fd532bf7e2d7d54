"""`koi tracker calibrate --image FRAME.png (or --source S) [--corners "u,v u,v u,v u,v"] --out cal.json`

With `--corners` (the image points of the tank's inner corners in the order tank (0, 0), (3, 0),
(3, 2), (0, 2)) it uses them. Without, it finds the tank's outline itself: the pale floor against
the darker walls (Otsu's threshold), the largest four-sided outline, then each side a line fitted
to sub-pixel edge points (where the brightness across the side crosses halfway between the floor
and the wall next to it) and the corners where the lines meet. Tank (0, 0) is the outline corner nearest
the image's bottom-left with x along the longer side (a tank seen upright starts at the
bottom-right: the frame stays right-handed); `--rotate180` starts from the opposite corner. It
prints the corners, the error at the corners through the homography and, for a found outline,
the RMS distance of the outline's edge points from its fitted sides.
"""

from __future__ import annotations

import argparse
import math
import sys

import cv2
import numpy as np

from koi.services.helpfmt import HelpFormatter
from koi.services.tracker.calibration import Calibration, CalibrationError, order_outline


class OutlineError(RuntimeError):
    pass


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker calibrate",
                                 description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", metavar="FRAME.png", help="a frame of the empty (or nearly empty) tank")
    src.add_argument("--source", metavar="S", help="grab one frame from a camera, file or stream")
    ap.add_argument("--corners", metavar='"u,v u,v u,v u,v"', help="the tank's inner corners in pixels, in the order "
                    "tank (0, 0), (3, 0), (3, 2), (0, 2)")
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


def find_outline(frame) -> tuple[np.ndarray, float]:
    """The tank's outline: four corners [4, 2] (px, unordered) and the RMS distance (px) of the
    outline's points from the fitted sides."""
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
    # each side: a line through sub-pixel edge points, each where the grey profile across the
    # side crosses halfway between its own floor and wall levels (uneven light moves a global
    # threshold, not a local midpoint); twice, the second time across the first pass's lines
    g = grey.astype(np.float32)
    corners = quad
    for half in (40.0, 8.0):
        lines, resid = [], []
        for i in range(4):
            line, r = _fit_side(g, corners[i], corners[(i + 1) % 4], half)
            lines.append(line)
            resid.append(r)
        corners = np.array([_meet(lines[i - 1], lines[i]) for i in range(4)])
    rms = float(np.sqrt(np.mean(np.concatenate(resid) ** 2)))
    return corners, rms


def _fit_side(g, a, b, half: float):
    """The line (point, direction) through the edge between a and b, from sub-pixel crossings
    on profiles +-half px across it, and the crossings' distances from it (px)."""
    h, w = g.shape
    L = np.linalg.norm(b - a)
    d = (b - a) / L
    n = np.array([-d[1], d[0]])
    offs = np.arange(-half, half + 0.25, 0.25)
    edge = []
    for f in np.linspace(0.1, 0.9, 40):
        c0 = a + f * L * d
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
    edge = np.array(edge)
    vx, vy, x0, y0 = cv2.fitLine(edge.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    p, u = np.array([x0, y0], dtype=np.float64), np.array([vx, vy], dtype=np.float64)
    return (p, u), (edge - p) @ np.array([-u[1], u[0]])


def _meet(l1, l2) -> np.ndarray:
    (p, u), (q, v) = l1, l2
    t = np.linalg.solve(np.array([u, -v]).T, q - p)
    return p + t[0] * u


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
    rms = None
    try:
        if a.corners:
            corners = parse_corners(a.corners)
            if a.rotate180:
                corners = np.roll(corners, 2, axis=0)
        else:
            found, rms = find_outline(frame)
            corners = order_outline(found, a.rotate180)
        cal = Calibration.from_corners(corners, size, cog_behind_head_marker_m=a.cog_behind_head_marker)
    except (ValueError, OutlineError, CalibrationError) as exc:
        print(f"koi tracker calibrate: error: {exc}", file=sys.stderr)
        return 2
    cal.save(a.out)
    names = ("(0, 0)", "(3, 0)", "(3, 2)", "(0, 2)")
    print("corners (px): " + "  ".join(f"tank {n} at {u:.1f},{v:.1f}" for n, (u, v) in zip(names, corners)))
    print(f"error at the corners through the homography: {cal.corner_error_m() * 1000:.3f} mm")
    if rms is not None:
        print(f"outline found: RMS distance of its edge points from the fitted sides {rms:.2f} px "
              f"({rms * cal.metres_per_pixel() * 1000:.1f} mm)")
    print(f"scale {cal.metres_per_pixel() * 1000:.2f} mm per pixel at the tank's centre; written {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
