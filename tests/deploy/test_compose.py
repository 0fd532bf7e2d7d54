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
