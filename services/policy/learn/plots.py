"""The learning-curve PNG (like the paper's Fig. 6A): every episode's reward and the mean of the
last 50, with the threshold."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def learning_curve(history: list[float], window: int, threshold: float, out: Path, title: str = "") -> None:
    r = np.asarray(history, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=100)
    if len(r):
        ep = np.arange(1, len(r) + 1)
        ax.plot(ep, r, ".", ms=1.5, alpha=0.35, color="tab:blue", label="episode reward")
        c = np.cumsum(np.concatenate([[0.0], r]))
        lo = np.maximum(ep - window, 0)
        ax.plot(ep, (c[ep] - c[lo]) / (ep - lo), color="tab:red", lw=1.5, label=f"mean of the last {window}")
    ax.axhline(threshold, color="k", ls="--", lw=1, label=f"threshold {threshold}")
    ax.set_xlabel("episode")
    ax.set_ylabel("episode reward (mean of r_k)")
    ax.set_ylim(-1.05, 1.05)
    ax.set_title(title or f"learning curve: {len(r)} episodes")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
