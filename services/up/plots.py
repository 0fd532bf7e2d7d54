"""The per-episode PNG of `koi up`: tank outline, desired curve, the fish's track, the start."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from koi.services.guidance.bezier import evaluate  # noqa: E402
from koi.services.guidance.curves import TANK  # noqa: E402


def draw_tank(ax, P, tracks=(), starts=(), fish=None, path_label: str | None = None) -> None:
    """Draw into a matplotlib axis: the tank outline, the desired curve (control points P, or None)
    with an arrow for its direction of travel, each track (xs, ys, label, color), each start
    (x, y, yaw) as a triangle with a heading arrow, and the fish now (x, y, yaw), if given. The legend
    goes outside the tank, right of it, so it never hides the data."""
    ax.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=2, color="0.3", label="tank (3 x 2 m)"))
    if P is not None:
        P = np.asarray(P, dtype=np.float64)
        (B,) = evaluate(P, np.linspace(0.0, 1.0, 400))
        ax.plot(B[:, 0], B[:, 1], "--", color="tab:blue", lw=1.5, label=path_label or f"desired (degree {len(P) - 1})")
        ax.plot(P[:, 0], P[:, 1], ":", color="0.7", lw=0.8, marker=".", ms=3, label="control points")
        i = 40  # direction of travel, 10 % along the curve
        ax.annotate("", xy=B[i + 4], xytext=B[i], arrowprops=dict(arrowstyle="-|>", color="tab:blue", lw=1.5))
        ax.plot(*B[-1], "s", color="tab:blue", ms=5, label="end of the path")
    for xs, ys, label, color in tracks:
        ax.plot(xs, ys, "-o" if len(xs) < 200 else "-", color=color, lw=1.0, ms=2.0, alpha=0.8, label=label)
    for j, (sx, sy, syaw) in enumerate(starts):
        ax.plot([sx], [sy], "k^", ms=7, label="start (arrow: heading)" if j == 0 else None)
        ax.annotate("", xy=(sx + 0.18 * np.cos(syaw), sy + 0.18 * np.sin(syaw)), xytext=(sx, sy),
                    arrowprops=dict(arrowstyle="-|>", color="k", lw=1.2))
    if fish is not None:
        fx, fy, fyaw = fish
        ax.annotate("", xy=(fx + 0.2 * np.cos(fyaw), fy + 0.2 * np.sin(fyaw)), xytext=(fx, fy),
                    arrowprops=dict(arrowstyle="-|>", color="tab:red", lw=2))
    ax.set_xlim(-0.1, TANK[0] + 0.1)
    ax.set_ylim(-0.1, TANK[1] + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, borderaxespad=0.0)


def plot_episode(rec: dict, out: Path, title: str = "") -> None:
    """Draw one metrics.json episode into the PNG file `out`."""
    st = rec["start"]
    fig, ax = plt.subplots(figsize=(9.5, 5.0), dpi=100)
    track = ([s["x"] for s in rec["steps"]], [s["y"] for s in rec["steps"]], "fish (pose at each step)", "tab:red")
    draw_tank(ax, rec["curve"]["control_points"], [track], [(st["x"], st["y"], st["yaw"])])
    ax.set_title(title or f"e_bar {rec['e_bar']:.3f} m, e_max {rec['e_max']:.3f} m, k_o {rec['k_o']}, {rec['reason']}")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def render_rgb(P, xs, ys, start=None, fish=None, title: str = "", size=(760, 400)) -> np.ndarray:
    """The same drawing as an RGB image, uint8 [height, width, 3] (Gymnasium's rgb_array)."""
    dpi = 80
    fig, ax = plt.subplots(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    draw_tank(ax, P, [(xs, ys, "fish", "tab:red")], [start] if start is not None else [], fish)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
