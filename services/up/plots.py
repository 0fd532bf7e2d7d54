"""The per-episode PNG of `koi up`: tank outline, desired curve, the fish's track, the start."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from koi.services.guidance.bezier import evaluate  # noqa: E402
from koi.services.guidance.curves import TANK  # noqa: E402


def plot_episode(rec: dict, out: Path, title: str = "") -> None:
    """Draw one metrics.json episode into the PNG file `out`."""
    P = np.asarray(rec["curve"]["control_points"], dtype=np.float64)
    (B,) = evaluate(P, np.linspace(0.0, 1.0, 400))
    xs = [s["x"] for s in rec["steps"]]
    ys = [s["y"] for s in rec["steps"]]
    fig, ax = plt.subplots(figsize=(7.5, 5.2), dpi=100)
    ax.add_patch(plt.Rectangle((0, 0), *TANK, fill=False, lw=2, color="0.3"))
    ax.plot(B[:, 0], B[:, 1], "--", color="tab:blue", lw=1.5, label=f"desired (degree {len(P) - 1})")
    ax.plot(P[:, 0], P[:, 1], ":", color="0.7", lw=0.8, marker=".", ms=3, label="control points")
    ax.plot(xs, ys, "-o", color="tab:red", lw=1.2, ms=2.5, label="fish (pose at each step)")
    st = rec["start"]
    ax.plot([st["x"]], [st["y"]], "k^", ms=8, label="start")
    ax.arrow(st["x"], st["y"], 0.15 * np.cos(st["yaw"]), 0.15 * np.sin(st["yaw"]), head_width=0.04, color="k")
    ax.set_xlim(-0.1, TANK[0] + 0.1)
    ax.set_ylim(-0.1, TANK[1] + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"e_bar {rec['e_bar']:.3f} m, e_max {rec['e_max']:.3f} m, k_o {rec['k_o']}, {rec['reason']}")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
