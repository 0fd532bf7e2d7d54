"""The per-episode PNG of `koi up`: tank outline, desired curve, the fish's track, the start."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from koi.services.guidance.bezier import evaluate  # noqa: E402
from koi.services.guidance.curves import TANK  # noqa: E402


def draw_tank(ax, P: np.ndarray, xs, ys, start=None, fish=None) -> None:
    """Draw the tank outline, the desired curve (control points P), the fish's track (xs, ys) and,
    if given, the start (x, y, yaw) and the fish now (x, y, yaw) into a matplotlib axis."""
    (B,) = evaluate(P, np.linspace(0.0, 1.0, 400))
    ax.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=2, color="0.3"))
    ax.plot(B[:, 0], B[:, 1], "--", color="tab:blue", lw=1.5, label=f"desired (degree {len(P) - 1})")
    ax.plot(P[:, 0], P[:, 1], ":", color="0.7", lw=0.8, marker=".", ms=3, label="control points")
    ax.plot(xs, ys, "-o", color="tab:red", lw=1.2, ms=2.5, label="fish (pose at each step)")
    if start is not None:
        sx, sy, syaw = start
        ax.plot([sx], [sy], "k^", ms=8, label="start")
        ax.arrow(sx, sy, 0.15 * np.cos(syaw), 0.15 * np.sin(syaw), head_width=0.04, color="k")
    if fish is not None:
        fx, fy, fyaw = fish
        ax.arrow(fx, fy, 0.2 * np.cos(fyaw), 0.2 * np.sin(fyaw), head_width=0.05, color="tab:red", zorder=5)
    ax.set_xlim(-0.1, TANK[0] + 0.1)
    ax.set_ylim(-0.1, TANK[1] + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_episode(rec: dict, out: Path, title: str = "") -> None:
    """Draw one metrics.json episode into the PNG file `out`."""
    P = np.asarray(rec["curve"]["control_points"], dtype=np.float64)
    st = rec["start"]
    fig, ax = plt.subplots(figsize=(9.0, 5.2), dpi=100)
    draw_tank(ax, P, [s["x"] for s in rec["steps"]], [s["y"] for s in rec["steps"]], (st["x"], st["y"], st["yaw"]))
    ax.set_title(title or f"e_bar {rec['e_bar']:.3f} m, e_max {rec['e_max']:.3f} m, k_o {rec['k_o']}, {rec['reason']}")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def render_rgb(P: np.ndarray, xs, ys, start=None, fish=None, title: str = "", size=(640, 440)) -> np.ndarray:
    """The same drawing as an RGB image, uint8 [height, width, 3] (Gymnasium's rgb_array)."""
    dpi = 80
    fig, ax = plt.subplots(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    draw_tank(ax, P, xs, ys, start, fish)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
