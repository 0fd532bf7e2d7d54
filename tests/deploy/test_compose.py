"""deploy/compose.yaml is a valid compose file whose commands are valid koi commands."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from koi.services.cli import COMMANDS

COMPOSE = Path(__file__).resolve().parents[2] / "deploy" / "compose.yaml"


def test_commands_are_koi_commands():
    commands = re.findall(r'command: \["(\w+)"', COMPOSE.read_text())
    assert set(commands) == {"router", "sim", "guidance", "policy", "record"}
    assert set(commands) <= set(COMMANDS)


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed")
def test_compose_config_validates():
    p = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


DEPLOY = COMPOSE.parent
ROOT = DEPLOY.parent


def test_the_image_serves_learned_policies_with_the_cpu_torch():
    """The image installs the learning extras (a learned policy and a hot swap need torch and
    onnxruntime), torch from the CPU wheel index before anything else asks for it, and the
    versions of constraints.txt; the build context leaves the virtual environment out."""
    text = DEPLOY.joinpath("Dockerfile").read_text()
    run = " ".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    assert '".[learn]"' in run and "-c constraints.txt" in run and "COPY pyproject.toml README.md constraints.txt" in run
    cpu = run.index("--index-url https://download.pytorch.org/whl/cpu")
    assert cpu < run.index('".[learn]"') and '"torch==2.13.0"' in run
    ignored = ROOT.joinpath(".dockerignore").read_text().split()
    assert ".venv/" in ignored and "runs/" in ignored and ".git/" in ignored
