"""The synthetic camera: the tank seen from above, with a fish whose body bends with its joints.

Draws, through a calibration's homography (so a tilted camera is a calibration whose corners
are not a rectangle) and its lens distortion if it has one, the tank floor with uneven lighting and vignetting, the walls around it,
moving caustic ripples, window glare, the robot (a rigid head, two servo links and the
peduncle with its caudal fin, bent by the joint angles as the physics fish is: link i points
along yaw - phi_1 - ... - phi_i), its red head marker and yellow tail marker, then lens blur and
sensor noise. Ground truth is the pose it was given: (x, y) the point the calibration's
`cog_behind_head_marker_m` puts behind the head marker, yaw the head's heading.

Every random choice (lighting field, glare spots, ripple directions, noise) comes from the seed;
`Look` holds the magnitudes, so a benchmark can render with seeds and magnitudes not used while
developing.

A 1280x720 frame takes a few ms, so the lab in a box's camera keeps 25 Hz on a small machine
beside the tracker and the rest: the blur is applied once to the static floor and, per frame,
only round the fish (the ripples and glare it would also smooth are smooth already); the sensor
noise is one seeded Gaussian field drawn at start, a window of it at a fresh random offset per
frame (every pixel a different draw from frame to frame). With a lens distortion the whole
picture is warped and blurred per frame, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from koi.services.tracker.calibration import TANK_CORNERS, Calibration, radial_lens

# the robot's outline along its spine, from the nose (s = 0) backwards, m
HEAD_MARKER_FROM_NOSE = 0.025
LINKS = (0.2, 0.065, 0.065, 0.113)  # head, servo links, peduncle with the fin (the physics fish's)
TAIL_MARKER_FROM_NOSE = 0.2 + 0.065 + 0.04  # on the second servo link
MARKER_RADIUS = {"head": 0.016, "tail": 0.013}  # m
_WIDTH = ((0.0, 0.012), (0.03, 0.040), (0.08, 0.052), (0.15, 0.048), (0.2, 0.040), (0.265, 0.032),
          (0.33, 0.024), (0.37, 0.016), (0.40, 0.014))  # (s, full width), m; the fin beyond
BODY_BGR = (58, 62, 70)
MARKER_BGR = {"head": (30, 30, 215), "tail": (30, 210, 235)}
NOISE_PAD = 48  # px: the noise field's margin, the range of a frame's random offset into it


ARUCO_LAYOUT = {"dictionary": "DICT_4X4_50", "size_m": 0.12,
                "markers": {"0": [0.3, 0.3], "1": [2.7, 0.3], "2": [2.7, 1.7], "3": [0.3, 1.7], "4": [1.5, 0.35],
                            "5": [1.5, 1.65], "6": [0.9, 1.0], "7": [2.1, 1.0]}}
"""ArUco markers on the floor for `koi tracker calibrate --aruco` (centres in tank m)."""


@dataclass(frozen=True)
class Look:
    """How hard the image is. Magnitudes in 8-bit grey levels unless said."""

    lighting: float = 0.25  # relative swing of the floor's brightness across the tank
    vignette: float = 0.2  # relative darkening at the image's corners
    ripples: float = 18.0  # caustic brightness
    glare_spots: int = 2
    glare: float = 120.0  # peak added brightness of a glare spot
    noise: float = 4.0  # sensor noise sigma
    blur: float = 0.8  # Gaussian blur sigma, px (0: none)


def default_calibration(size=(1280, 720), tilt: float = 0.02, k1: float = 0.0) -> Calibration:
    """A camera over the 3 x 2 m tank filling most of an image of `size` (w, h), tank (0, 0) at
    the bottom-left, the far side a little narrower by `tilt` (a camera not quite square to the
    water), radial lens distortion k1 (`calibration.radial_lens`)."""
    w, h = size
    mx, my = 0.06 * w, 0.06 * h
    sx = (w - 2 * mx) / TANK_CORNERS[1, 0]
    sy = (h - 2 * my) / TANK_CORNERS[2, 1]
    s = min(sx, sy)
    ox, oy = (w - s * 3.0) / 2, (h - s * 2.0) / 2
    k = tilt * s * 3.0
    corners = np.array([[ox, h - oy], [ox + 3.0 * s, h - oy], [ox + 3.0 * s - k, oy], [ox + k, oy]])
    cal = Calibration.from_corners(corners, size)
    dist = radial_lens(size, k1)
    if dist is None:
        return cal
    # the same tank seen through the lens: the corners move to their distorted places
    cal.distortion = dist
    return Calibration.from_corners(cal.distort(corners), size, distortion=dist)


def spine(x, y, yaw, joints, cog_behind_marker: float):
    """Points along the robot's spine [n, 2] (m) with their arc length from the nose [n] and the
    direction of each point's link [n] (rad)."""
    phi = np.zeros(3) if joints is None else np.asarray(joints, dtype=np.float64)
    e = np.array([math.cos(yaw), math.sin(yaw)])
    nose = np.array([x, y]) + (cog_behind_marker + HEAD_MARKER_FROM_NOSE) * e
    angles = [yaw, yaw - phi[0], yaw - phi[0] - phi[1], yaw - phi.sum()]
    pts, ss, dirs = [nose], [0.0], [yaw]
    p, s = nose, 0.0
    for L, a in zip(LINKS, angles):
        n = max(2, int(round(L / 0.01)))
        d = np.array([math.cos(a), math.sin(a)])
        for i in range(1, n + 1):
            pts.append(p - d * L * i / n)
            ss.append(s + L * i / n)
            dirs.append(a)
        p, s = p - d * L, s + L
    return np.array(pts), np.array(ss), np.array(dirs)


def point_at(pts, ss, s):
    """The spine point at arc length s (m) from the nose."""
    i = int(np.clip(np.searchsorted(ss, s), 1, len(ss) - 1))
    f = (s - ss[i - 1]) / (ss[i] - ss[i - 1])
    return pts[i - 1] + f * (pts[i] - pts[i - 1])


class Renderer:
    """Frames of one tank and camera; `render` draws one (BGR uint8, the calibration's size)."""

    def __init__(self, cal: Calibration, seed: int = 0, look: Look = Look(), markers: bool = True,
                 aruco: dict | None = None):
        self.cal = cal
        self.aruco = aruco  # {"dictionary": name, "size_m": side, "markers": {id: [x, y]}} drawn on the floor
        self.markers = markers  # draw the head and tail markers (False: a robot for marker-less mode)
        self.look = look
        self.rng = np.random.default_rng(seed)
        w, h = cal.image_size
        self.size = (w, h)
        self._background()
        self._ripple_setup()
        self._glare_setup()
        self._lens_setup()

    # --- static parts -----------------------------------------------------------------------------
    def _background(self) -> None:
        w, h = self.size
        rng, look = self.rng, self.look
        u, v = np.meshgrid(np.linspace(-1, 1, w, dtype=np.float32), np.linspace(-1, 1, h, dtype=np.float32))
        gain = np.ones((h, w), np.float32)
        for _ in range(3):  # smooth, uneven lighting
            fx, fy, ph = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2), rng.uniform(0, 2 * math.pi)
            gain += look.lighting / 3 * np.cos(math.pi * (fx * u + fy * v) + ph).astype(np.float32)
        gain *= 1.0 - look.vignette * (u**2 + v**2) / 2
        floor = np.array([196, 188, 172], np.float32)  # a pale tank floor, BGR
        wall = np.array([110, 112, 104], np.float32)
        img = gain[..., None] * floor
        inside = np.zeros((h, w), np.uint8)
        cv2.fillPoly(inside, [np.round(self.to_px(TANK_CORNERS)).astype(np.int32)], 1, cv2.LINE_AA)
        img = np.where(inside[..., None] > 0, img, gain[..., None] * wall)
        if self.aruco:
            img = self._draw_aruco(img, gain)
        self.inside = inside
        self.base_u8 = np.clip(img, 0, 255).astype(np.uint8)
        self.base_blur = self._blur(self.base_u8)
        self._noise_setup()

    def _noise_setup(self) -> None:
        """The sensor noise field, (h + NOISE_PAD) x (w + NOISE_PAD) x 3 grey levels rounded, kept as
        its positive and negative parts (uint8), so that adding one and subtracting the other
        saturates as adding the signed noise would."""
        w, h = self.size
        self.noise_pos = self.noise_neg = None
        if self.look.noise <= 0:
            return
        n = np.rint(self.rng.standard_normal((h + NOISE_PAD, w + NOISE_PAD, 3), dtype=np.float32) * self.look.noise)
        self.noise_pos = np.clip(n, 0, 255).astype(np.uint8)
        self.noise_neg = np.clip(-n, 0, 255).astype(np.uint8)

    def _blur(self, img: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(img, (0, 0), self.look.blur) if self.look.blur > 0 else img.copy()

    def _draw_aruco(self, img, gain):
        """The layout's ArUco markers printed on the floor (black on white, a white margin round
        each), lit like the floor."""
        w, h = self.size
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.aruco["dictionary"]))
        side = float(self.aruco["size_m"])
        for i, (x, y) in self.aruco["markers"].items():
            px = 120
            tag = cv2.aruco.generateImageMarker(d, int(i), px)
            margin = px // 6
            tag = cv2.copyMakeBorder(tag, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
            full = side * (px + 2 * margin) / px
            # the printed square's corners in the image: tag pixel (0, 0) is its top-left (tank +y up)
            xy = np.array([[x - full / 2, y + full / 2], [x + full / 2, y + full / 2], [x + full / 2, y - full / 2],
                           [x - full / 2, y - full / 2]])
            n = tag.shape[0]
            src = np.float32([[0, 0], [n, 0], [n, n], [0, n]])
            M = cv2.getPerspectiveTransform(src, self.to_px(xy).astype(np.float32))
            ink = cv2.warpPerspective(tag.astype(np.float32) / 255.0, M, (w, h), flags=cv2.INTER_LINEAR, borderValue=-1)
            paper = ink >= 0
            shade = (20 + 215 * np.clip(ink, 0, 1)) * gain
            img = np.where(paper[..., None], shade[..., None] * np.array([1.0, 1.0, 1.0], np.float32), img)
        return img

    def _ripple_setup(self) -> None:
        w, h = self.size
        self.rw, self.rh = max(8, w // 4), max(8, h // 4)
        u, v = np.meshgrid(np.arange(self.rw, dtype=np.float32), np.arange(self.rh, dtype=np.float32))
        self.ru, self.rv = u, v
        self.inside_small = cv2.resize(self.inside.astype(np.float32), (self.rw, self.rh), interpolation=cv2.INTER_AREA)
        self.waves = [(self.rng.uniform(0, 2 * math.pi), self.rng.uniform(0.08, 0.2), self.rng.uniform(0.6, 1.6),
                       self.rng.uniform(0, 2 * math.pi)) for _ in range(3)]

    def _glare_setup(self) -> None:
        w, h = self.size
        g = np.zeros((h, w), np.float32)
        for _ in range(self.look.glare_spots):
            cx, cy = self.rng.uniform(0.15 * w, 0.85 * w), self.rng.uniform(0.15 * h, 0.85 * h)
            ax, ay = self.rng.uniform(0.02, 0.06) * w, self.rng.uniform(0.01, 0.04) * h
            u, v = np.meshgrid(np.arange(w, dtype=np.float32) - cx, np.arange(h, dtype=np.float32) - cy)
            g += np.exp(-((u / ax) ** 2 + (v / ay) ** 2))
        self.glare_u8 = cv2.cvtColor(np.clip(self.look.glare * np.minimum(g, 1.2), 0, 255).astype(np.uint8),
                                     cv2.COLOR_GRAY2BGR)

    def _lens_setup(self) -> None:
        """With a lens distortion in the calibration, the map from each camera pixel to its place
        in the undistorted picture the rest of the renderer draws."""
        self.lens_map = None
        if self.cal.distortion is None:
            return
        w, h = self.size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        src = self.cal.undistort(np.stack([u, v], -1).reshape(-1, 2)).reshape(h, w, 2).astype(np.float32)
        self.lens_map = (src[..., 0].copy(), src[..., 1].copy())

    # --- per frame --------------------------------------------------------------------------------
    def to_px(self, xy) -> np.ndarray:
        """Tank metres [..., 2] -> undistorted pixels (the calibration's homography; a lens
        distortion is applied to the whole picture at the end)."""
        return self.cal.to_image(xy)

    def ripples(self, t: float) -> np.ndarray:
        """The caustic pattern at time t (s) inside the tank, full size, grey levels (uint8)."""
        acc = np.zeros((self.rh, self.rw), np.float32)
        for ang, k, om, ph in self.waves:
            acc += np.cos(k * (math.cos(ang) * self.ru + math.sin(ang) * self.rv) - om * t + ph)
        caustic = np.minimum(np.maximum(acc - 1.0, 0.0) ** 2 * (self.look.ripples / 4.0), 255.0) * self.inside_small
        return cv2.resize(caustic.astype(np.uint8), self.size, interpolation=cv2.INTER_LINEAR)

    def render(self, x: float, y: float, yaw: float, joints=None, t: float = 0.0, fish: bool = True) -> np.ndarray:
        """One frame with the fish at pose (x, y, yaw) (m, rad; the calibration's point and the
        head's heading) and joint angles `joints` [3] (rad), at time t (s)."""
        look = self.look
        rip = cv2.cvtColor(self.ripples(t), cv2.COLOR_GRAY2BGR) if look.ripples > 0 else None
        if self.lens_map is not None:  # the whole picture through the lens, then blurred
            img = self.base_u8.copy()
            if rip is not None:
                cv2.add(img, rip, dst=img)
            if fish:
                self._fill(img, self._fish_polys(x, y, yaw, joints), (0, 0))
            if look.glare_spots:
                cv2.add(img, self.glare_u8, dst=img)
            img = self._blur(cv2.remap(img, *self.lens_map, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        else:
            img = self.base_blur.copy()
            if rip is not None:
                cv2.add(img, rip, dst=img)
            if fish:
                self._fish_sharp_then_blurred(img, self._fish_polys(x, y, yaw, joints), rip)
            if look.glare_spots:
                cv2.add(img, self.glare_u8, dst=img)
        if self.noise_pos is not None:
            w, h = self.size
            dy, dx = (int(v) for v in self.rng.integers(0, NOISE_PAD + 1, 2))
            cv2.add(img, self.noise_pos[dy:dy + h, dx:dx + w], dst=img)
            cv2.subtract(img, self.noise_neg[dy:dy + h, dx:dx + w], dst=img)
        return img

    def _fish_sharp_then_blurred(self, img: np.ndarray, polys, rip) -> None:
        """Draw the fish on the sharp floor and ripples `rip` (BGR, or None) within its bounding box
        (plus the blur's reach), blur that patch and put its inside, where the blur saw the whole
        kernel, in `img`."""
        w, h = self.size
        allpts = np.concatenate([p for p, _ in polys]) / 16.0
        reach = int(math.ceil(3 * self.look.blur)) + 2 if self.look.blur > 0 else 1
        x0, y0 = np.floor(allpts.min(0)).astype(int) - 2 * reach
        x1, y1 = np.ceil(allpts.max(0)).astype(int) + 2 * reach + 1
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 <= x0 or y1 <= y0:
            return  # the fish is outside the picture
        patch = self.base_u8[y0:y1, x0:x1].copy()
        if rip is not None:
            cv2.add(patch, rip[y0:y1, x0:x1], dst=patch)
        self._fill(patch, polys, (x0, y0))
        patch = self._blur(patch)
        # the patch's border (one reach wide) saw the patch's edge, not the picture: keep img's there
        # unless the patch reaches the picture's own edge (the blur's border rule is the same)
        ix0 = x0 if x0 == 0 else x0 + reach
        iy0 = y0 if y0 == 0 else y0 + reach
        ix1 = x1 if x1 == w else x1 - reach
        iy1 = y1 if y1 == h else y1 - reach
        img[iy0:iy1, ix0:ix1] = patch[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]

    def _fill(self, img: np.ndarray, polys, origin) -> None:
        off = np.array([origin[0] * 16, origin[1] * 16], np.int32)
        for poly, colour in polys:
            cv2.fillPoly(img, [poly - off], colour, cv2.LINE_AA, shift=4)

    def _fish_polys(self, x, y, yaw, joints) -> list:
        """The robot's outlines in the picture, [(points [n, 2] int32 in 1/16 px, BGR)]: the body,
        the caudal fin, then the markers if drawn."""
        pts, ss, dirs = spine(x, y, yaw, joints, self.cal.cog_behind_head_marker_m)
        wid = np.interp(ss, [s for s, _ in _WIDTH], [w for _, w in _WIDTH])
        nrm = np.stack([-np.sin(dirs), np.cos(dirs)], -1)
        left, right = pts + nrm * wid[:, None] / 2, pts - nrm * wid[:, None] / 2
        body = np.concatenate([left, right[::-1]])
        # the caudal fin: a forked plate at the end of the peduncle
        tip, d = pts[-1], np.array([math.cos(dirs[-1]), math.sin(dirs[-1])])
        n = np.array([-d[1], d[0]])
        fin_root = point_at(pts, ss, ss[-1] - 0.05)
        fin = np.array([fin_root + 0.008 * n, tip - 0.03 * d + 0.055 * n, tip - 0.012 * d, tip - 0.03 * d - 0.055 * n,
                        fin_root - 0.008 * n])
        polys = [(self._int(body), BODY_BGR), (self._int(fin), BODY_BGR)]
        for name, s in (("head", HEAD_MARKER_FROM_NOSE), ("tail", TAIL_MARKER_FROM_NOSE)) if self.markers else ():
            c = point_at(pts, ss, s)
            r = MARKER_RADIUS[name]
            ang = np.linspace(0, 2 * math.pi, 24, endpoint=False)
            ring = c + r * np.stack([np.cos(ang), np.sin(ang)], -1)
            polys.append((self._int(ring), MARKER_BGR[name]))
        return polys

    def _int(self, xy) -> np.ndarray:
        return np.round(self.to_px(xy) * 16).astype(np.int32)
