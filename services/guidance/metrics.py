"""The evaluation metrics of section 4.2 (Table 2), over the poses 0..K of a run."""

from __future__ import annotations

import numpy as np

R_STAR = 0.1
"""Satisfactory tracking range R* of section 3.1, metres."""


def e_bar(d) -> float:
    """Mean tracking error |d(k)| over poses 0..K, metres."""
    return float(np.mean(np.abs(np.asarray(d, dtype=np.float64))))


def e_max(d) -> float:
    """Largest tracking error |d(k)| over poses 0..K, metres."""
    return float(np.max(np.abs(np.asarray(d, dtype=np.float64))))


def k_o(d, r_star: float = R_STAR) -> int:
    """Overshooting times: the number of poses with |d(k)| > R*."""
    return int(np.sum(np.abs(np.asarray(d, dtype=np.float64)) > r_star))


def summary(d) -> dict:
    """{"e_bar", "e_max", "k_o"} of one run."""
    return {"e_bar": e_bar(d), "e_max": e_max(d), "k_o": k_o(d)}
