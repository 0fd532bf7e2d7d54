"""`koi tracker render --out DIR`: a synthetic overhead video with ground truth.

A physics fish (walls on) swims for `--seconds` under a simple steering rule (it heads for
points on an ellipse round the tank's centre, with a seeded wobble, so the run has turns and
passes near the walls); every 0.04 s the renderer (`koi.services.tracker.render`) draws the frame.
Writes DIR/video.avi (MPEG-4 part 2, XVID, by default: it decodes in about 40 % of MJPG's time; `--codec
mjpg` for MJPG, 25 fps), DIR/truth.jsonl (`frame`, `t`, `x`, `y`, `yaw`, `joints`:
the pose the tracker should report and the joint angles), DIR/calibration.json (the synthetic
camera's: `--tilt`, `--k1` lens distortion) and DIR/frame0.png (the empty tank, for `koi tracker
calibrate --image`); with `--aruco` also DIR/aruco.png and DIR/aruco.json (ArUco markers on the
floor and their layout, for `koi tracker calibrate --aruco`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from koi.services.helpfmt import HelpFormatter
from koi.services.tracker.render import ARUCO_LAYOUT, Look, Renderer, default_calibration

FPS = 25.0
CODECS = {"xvid": "XVID", "mjpg": "MJPG"}  # --codec -> the writer's fourcc


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi tracker render",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--size", default="1280x720", help="WxH: 1280x720 or 1920x1080 (or any)")
    ap.add_argument("--seed", type=int, default=0, help="the fish's wobble and the look's random choices")
    ap.add_argument("--tilt", type=float, default=0.02, help="the far side's narrowing (a camera not square to the water)")
    for f in ("lighting", "vignette", "ripples", "glare", "noise", "blur"):
        ap.add_argument(f"--{f}", type=float, default=getattr(Look(), f), help=f"Look.{f}")
    ap.add_argument("--glare-spots", type=int, default=Look().glare_spots)
    ap.add_argument("--no-markers", action="store_true", help="a robot without the head and tail markers (marker-less mode)")
    ap.add_argument("--aruco", action="store_true",
                    help="also DIR/aruco.png, the empty tank with ArUco markers on the floor, and their layout DIR/aruco.json "
                         "(koi tracker calibrate --aruco)")
    ap.add_argument("--k1", type=float, default=0.0, help="the lens's radial distortion (focal length the image width; "
                    "negative: barrel)")
    ap.add_argument("--codec", choices=sorted(CODECS), default="xvid", help="the video's codec")
    return ap


def steer(x, y, yaw, t, rng_phase, X) -> float:
    """u (rad), one of the inputs X, toward a point ahead on an ellipse round the tank's centre."""
    a = math.atan2((y - 1.0) / 0.6, (x - 1.5) / 1.1) + 0.6
    tx, ty = 1.5 + 1.1 * math.cos(a), 1.0 + 0.6 * math.sin(a)
    want = math.atan2(ty - y, tx - x) + 0.35 * math.sin(0.4 * t + rng_phase)
    err = math.remainder(want - yaw, 2 * math.pi)
    return float(X[np.argmin(np.abs(X - np.clip(0.6 * err, X.min(), X.max())))])


def main(argv=None) -> int:
    from koi.services.sim.fishmodel import FishModel, Walls
    from koi.services.sim.physics import PhysicsFish
    from koi.services.sim.surrogate import SurrogateModel

    ap = parser()
    a = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        ap.error(f"--size must be WxH, got {a.size!r}")
    if w < 64 or h < 64:
        ap.error("--size must be at least 64x64")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cal = default_calibration((w, h), a.tilt, a.k1)
    cal.save(out / "calibration.json")
    look = Look(lighting=a.lighting, vignette=a.vignette, ripples=a.ripples, glare_spots=a.glare_spots, glare=a.glare,
                noise=a.noise, blur=a.blur)
    ren = Renderer(cal, seed=a.seed, look=look, markers=not a.no_markers)
    cv2.imwrite(str(out / "frame0.png"), ren.render(0, 0, 0, fish=False))
    if a.aruco:
        cv2.imwrite(str(out / "aruco.png"), Renderer(cal, seed=a.seed, look=look, aruco=ARUCO_LAYOUT).render(0, 0, 0, fish=False))
        (out / "aruco.json").write_text(json.dumps({k: ARUCO_LAYOUT[k] for k in ("dictionary", "markers")}, indent=1) + "\n")
    fourcc = CODECS[a.codec]
    writer = cv2.VideoWriter(str(out / "video.avi"), cv2.VideoWriter_fourcc(*fourcc), FPS, (w, h))
    if not writer.isOpened():
        print(f"koi tracker render: error: OpenCV cannot write {fourcc} video here (try --codec mjpg)", file=sys.stderr)
        return 2
    rng = np.random.default_rng(a.seed)
    fish = PhysicsFish(1, FishModel.default().with_effects(walls=Walls()))
    fish.reset(0.5, 0.5 + rng.uniform(0, 0.3), 0.3)
    phase = rng.uniform(0, 2 * math.pi)
    X = np.asarray(SurrogateModel.default().X)  # Table 1's inputs, rad
    dt = fish.model.dt
    per_frame = round(1 / FPS / dt)
    per_step = round(fish.model.cpg.h / dt)
    n_frames = int(a.seconds * FPS)
    u = 0.0
    with open(out / "truth.jsonl", "w") as truth:
        for i in range(n_frames * per_frame):
            if i % per_step == 0:
                if i:
                    fish.end_step(np.array([u]))
                x, y, yaw = (float(v[0]) for v in fish.pose())
                u = steer(x, y, yaw, i * dt, phase, X)
            fish.substep(np.array([u]))
            if (i + 1) % per_frame == 0:
                k = (i + 1) // per_frame - 1
                x, y, yaw = (float(v[0]) for v in fish.pose())
                joints = fish.phi[0].tolist()
                writer.write(ren.render(x, y, yaw, joints, t=k / FPS))
                truth.write(json.dumps({"frame": k, "t": round(k / FPS, 6), "x": x, "y": y,
                                        "yaw": math.remainder(yaw, 2 * math.pi), "joints": joints}) + "\n")
    writer.release()
    print(f"{n_frames} frames ({w}x{h}, {FPS:g} fps, {fourcc}) in {out}/video.avi; truth in {out}/truth.jsonl")
    return 0


if __name__ == "__main__":
    sys.exit(main())
