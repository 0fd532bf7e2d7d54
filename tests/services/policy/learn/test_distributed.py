"""Data-parallel A2C with torch.distributed: two CPU workers under torchrun --standalone (gloo)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def torchrun() -> str:
    exe = Path(sys.executable).with_name("torchrun")
    return str(exe) if exe.exists() else shutil.which("torchrun")


@pytest.mark.skipif(torchrun() is None, reason="torchrun is not installed")
def test_two_cpu_workers(tmp_path):
    out = tmp_path / "dist"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([torchrun(), "--standalone", "--nproc_per_node", "2", "-m", "koi.services.policy.learn.train",
                        "--algo", "a2c", "--envs", "64", "--rollout", "2", "--seed", "4", "--max-episodes", "600", "--eval-episodes", "50",
                        "--no-progress", "--out", str(out)], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads((out / "train.json").read_text())
    t = doc["train"]
    assert t["workers"] == 2 and t["replicas_in_sync"] is True
    assert t["episodes"] >= 600 and t["stopped_by"] in ("max_episodes", "threshold")
    assert t["env_steps"] == 2 * 64 * 2 * t["iterations"]  # both workers' fish, rollout 2
    assert (out / "policy.pt").exists() and (out / "policy.onnx").exists()
