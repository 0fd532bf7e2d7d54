"""What a policy is to the rest of Koi: observation s_k in, action index m (0..6) out."""

from __future__ import annotations

from typing import Protocol

M_PREV_DEFAULT = 3
"""The previous action a policy that sees it (`last_action`) is given before a run's first step:
X^4, the straight command u = 0."""


def obs_delta(obs, obs_prev):
    """What a policy with `last_obs` sees beside s_k: s_k - s_{k-1} [..., 5] (t_a, v m/s, d m, alpha
    rad, beta rad), the angles' differences wrapped to (-pi, pi]. At a run's first step there is no
    s_{k-1}: pass obs itself (zeros, the ONNX input's default). numpy or torch arrays."""
    from koi.services.angles import wrap_angle
    from koi.services.arrays import array_namespace

    xp = array_namespace(obs, obs_prev)
    d = obs - obs_prev
    return xp.concat([d[..., :3], wrap_angle(d[..., 3:])], axis=-1)


def hand_s_left(policy, s_left) -> None:
    """Give a policy trained with `see_end` the arc length from P to the path's end (m; None: not
    known, the input's default) for its next decision. Any other policy has no such input: nothing."""
    if getattr(policy, "see_end", False):
        policy.see_s_left(s_left)


class Policy(Protocol):
    """A policy decides action m (0..6, index into X^1..X^7) from s_k = [t_a, v, d, alpha, beta]."""

    name: str
    """Which policy and version, sent in every action's `policy` field."""

    def reset(self) -> None:
        """Forget per-run state (called at k = 0)."""

    def act(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> int:
        """Action index for observation s_k (units: -, m/s, m, rad, rad)."""
