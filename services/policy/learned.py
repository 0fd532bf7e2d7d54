"""Learned policies behind the Policy interface: a Koi checkpoint (torch) or an ONNX model
(onnxruntime). Both decide greedily: the action of highest probability (the argmax of the logits).

A policy trained with `last_action` also reads the action its fish swam in the previous step: the
policy keeps it (its own last decision, or the action the caller says was sent, after a hot swap:
`see_action`), starting each run (`reset`) from M_PREV_DEFAULT. A policy trained with `last_obs`
also reads obs_delta = s_k - s_{k-1} (`koi.services.policy.base.obs_delta`; zeros at a run's first
step; after a hot swap mid-run the service hands the new policy the observation it answered last:
`see_obs`). A policy trained with `see_end` also reads s_left, the arc length from P to the path's
end (m), which the caller hands it before each decision (`see_s_left`; without it, the input's
default: an end too far ahead to matter). Such a policy has state per fish, so a caller running
several fish at once gives each its own (`fresh`).

torch and onnxruntime are imported only when such a policy is loaded, so a service serving the
LOS baseline does not pay for them.
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np

from koi.services.policy.base import M_PREV_DEFAULT, obs_delta

TEST_OBS = np.array([[0, 0.0, 0.0, 0.0, 0.0], [1, 0.3, 0.2, -0.5, 0.3], [0, 0.2, -0.6, 3.0, -3.0]], dtype=np.float32)


class PolicyLoadError(ValueError):
    """A policy file or update that cannot be served; the text says why."""


class LearnedPolicy:
    """Greedy policy over a logits function (obs [B, 5], m_prev [B, 1] or None, obs_delta [B, 5] or
    None, s_left [B, 1] or None) -> [B, 7]; with `last_action` it feeds the previous step's action
    as m_prev, with `last_obs` the change of the observation since the previous step as obs_delta,
    with `see_end` the s_left it was last handed (`see_s_left`) for this decision."""

    def __init__(self, logits_fn, name: str, fmt: str, last_action: bool = False, last_obs: bool = False,
                 see_end: bool = False):
        self.logits_fn, self.name, self.format = logits_fn, name, fmt
        self.last_action, self.last_obs, self.see_end = bool(last_action), bool(last_obs), bool(see_end)
        self.version = name.split("/", 1)[-1]
        self.m_prev = M_PREV_DEFAULT
        self.obs_prev: np.ndarray | None = None  # s_{k-1} [1, 5], None at a run's first step
        self.s_left: float | None = None  # for the next decision only

    def reset(self) -> None:
        self.m_prev = M_PREV_DEFAULT
        self.obs_prev = None
        self.s_left = None

    def fresh(self) -> "LearnedPolicy":
        """The same policy (weights shared) with its own per-run state, reset."""
        other = copy.copy(self)
        other.reset()
        return other

    def logits(self, obs: np.ndarray, m_prev=None, delta=None, s_left=None) -> np.ndarray:
        """Logits [B, 7] for obs [B, 5]; m_prev [B, 1] (action indices), delta [B, 5] (obs_delta) and
        s_left [B, 1] (m), each or None: the default."""
        m = None if m_prev is None or not self.last_action else np.asarray(m_prev, dtype=np.float32)
        dl = None if delta is None or not self.last_obs else np.asarray(delta, dtype=np.float32)
        sl = None if s_left is None or not self.see_end else np.asarray(s_left, dtype=np.float32)
        return np.asarray(self.logits_fn(np.asarray(obs, dtype=np.float32), m, dl, sl))

    def see_action(self, m: int) -> None:
        """The action the fish swims now, when this policy did not decide it (it was swapped in mid-run)."""
        self.m_prev = int(m)

    def see_obs(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> None:
        """The observation of the previous step, when this policy did not see it (swapped in mid-run)."""
        self.obs_prev = np.array([[t_a, v, d, alpha, beta]], dtype=np.float32)

    def see_s_left(self, s_left: float | None) -> None:
        """The arc length from P to the path's end for the next decision, m (None: not known)."""
        self.s_left = None if s_left is None else float(s_left)

    def act(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> int:
        obs = np.array([[t_a, v, d, alpha, beta]], dtype=np.float32)
        delta = obs_delta(obs, obs if self.obs_prev is None else self.obs_prev) if self.last_obs else None
        left = None if self.s_left is None or not self.see_end else np.array([[self.s_left]], dtype=np.float32)
        m = int(np.argmax(self.logits(obs, np.array([[self.m_prev]], dtype=np.float32), delta, left)[0]))
        self.m_prev, self.obs_prev, self.s_left = m, obs, None
        return m


def _check(policy: LearnedPolicy) -> LearnedPolicy:
    try:
        out = policy.logits(TEST_OBS)
        if policy.last_action or policy.last_obs or policy.see_end:  # and with each extra input per row
            policy.logits(TEST_OBS, np.array([[0], [3], [6]], dtype=np.float32), TEST_OBS[::-1] - TEST_OBS,
                          np.array([[0.0], [0.3], [5.0]], dtype=np.float32))
    except Exception as exc:
        raise PolicyLoadError(f"test forward pass failed ({type(exc).__name__}: {str(exc)[:200]})") from None
    if out.shape != (3, 7):
        raise PolicyLoadError(f"policy maps [3, 5] observations to {list(out.shape)}, not [3, 7] logits")
    if not np.all(np.isfinite(out)):
        raise PolicyLoadError("policy gives non-finite logits")
    return policy


def load_policy_bytes(blob: bytes, fmt: str) -> LearnedPolicy:
    """A checked policy from a file's bytes; fmt is "koi-checkpoint" or "onnx"."""
    if fmt == "koi-checkpoint":
        import torch

        from koi.services.policy.learn.nets import CheckpointError, load_checkpoint

        try:
            actor, ck = load_checkpoint(bytes(blob))
        except CheckpointError as exc:
            raise PolicyLoadError(str(exc)) from None

        def logits(obs, m_prev=None, delta=None, s_left=None):
            with torch.no_grad():
                return actor(*(None if a is None else torch.from_numpy(a) for a in (obs, m_prev, delta, s_left))).numpy()

        return _check(LearnedPolicy(logits, f"{ck['algo']}/{ck['version']}", fmt, actor.last_action, actor.last_obs,
                                    actor.see_end))
    if fmt == "onnx":
        try:
            from koi.services.policy.learn.export import OnnxPolicyRunner

            runner = OnnxPolicyRunner(bytes(blob))
        except Exception as exc:
            raise PolicyLoadError(f"not a usable ONNX policy ({type(exc).__name__}: {str(exc)[:200]})") from None
        name = runner.metadata.get("koi_policy") or f"onnx/{hashlib.sha256(blob).hexdigest()[:12]}"
        return _check(LearnedPolicy(runner, name, fmt, runner.last_action, runner.last_obs, runner.see_end))
    raise PolicyLoadError(f"unknown policy format {fmt!r}")


def load_policy_file(path: str | Path) -> LearnedPolicy:
    """A checked policy from policy.pt (a Koi checkpoint) or policy.onnx."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise PolicyLoadError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return load_policy_bytes(blob, "onnx" if path.suffix == ".onnx" else "koi-checkpoint")
    except PolicyLoadError as exc:
        raise PolicyLoadError(f"{path}: {exc}") from None
