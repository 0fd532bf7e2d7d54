"""Learned policies behind the Policy interface: a Koi checkpoint (torch) or an ONNX model
(onnxruntime). Both decide greedily: the action of highest probability (the argmax of the logits).

torch and onnxruntime are imported only when such a policy is loaded, so a service serving the
LOS baseline does not pay for them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

TEST_OBS = np.array([[0, 0.0, 0.0, 0.0, 0.0], [1, 0.3, 0.2, -0.5, 0.3], [0, 0.2, -0.6, 3.0, -3.0]], dtype=np.float32)


class PolicyLoadError(ValueError):
    """A policy file or update that cannot be served; the text says why."""


class LearnedPolicy:
    """Greedy policy over a logits function obs [B, 5] -> [B, 7]."""

    def __init__(self, logits_fn, name: str, fmt: str):
        self.logits_fn, self.name, self.format = logits_fn, name, fmt
        self.version = name.split("/", 1)[-1]

    def reset(self) -> None:
        pass

    def logits(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.logits_fn(np.asarray(obs, dtype=np.float32)))

    def act(self, t_a: int, v: float, d: float, alpha: float, beta: float) -> int:
        return int(np.argmax(self.logits(np.array([[t_a, v, d, alpha, beta]], dtype=np.float32))[0]))


def _check(policy: LearnedPolicy) -> LearnedPolicy:
    try:
        out = policy.logits(TEST_OBS)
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

        def logits(obs):
            with torch.no_grad():
                return actor(torch.from_numpy(obs)).numpy()

        return _check(LearnedPolicy(logits, f"{ck['algo']}/{ck['version']}", fmt))
    if fmt == "onnx":
        try:
            from koi.services.policy.learn.export import OnnxPolicyRunner

            runner = OnnxPolicyRunner(bytes(blob))
        except Exception as exc:
            raise PolicyLoadError(f"not a usable ONNX policy ({type(exc).__name__}: {str(exc)[:200]})") from None
        name = runner.metadata.get("koi_policy") or f"onnx/{hashlib.sha256(blob).hexdigest()[:12]}"
        return _check(LearnedPolicy(runner, name, fmt))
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
