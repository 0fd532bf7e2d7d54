"""The `koi` command: its list, `koi help`, a bare `koi`, and every command's options with help and
their defaults shown."""

import argparse
import importlib
import subprocess
import sys

import pytest

from koi.services.cli import COMMANDS, main

PARSERS = {name: module for name, (module, _) in COMMANDS.items()}
PARSERS["policy push"] = "koi.services.policy.push"


def run(*args):
    return subprocess.run([sys.executable, "-m", "koi.services.cli", *args], capture_output=True, text=True, timeout=60)


def test_bare_koi_exits_2_with_usage():
    p = run()
    assert p.returncode == 2 and "usage: koi <command>" in p.stderr and "train" in p.stderr


def test_koi_help_lists_aligned_commands_and_help_command_shows_options(capsys):
    assert main(["help"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("  ")]
    assert {r.split()[0] for r in rows} >= set(COMMANDS) | {"help"}
    name_ends = [2 + len(r[2:].split()[0]) for r in rows]
    starts = {len(r) - len(r[end:].lstrip()) for r, end in zip(rows, name_ends)}
    assert len(starts) == 1, starts  # every description starts in the same column
    with pytest.raises(SystemExit) as e:
        main(["help", "record"])
    assert e.value.code == 0 and "--rotate-mb" in capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_option_has_help_and_shows_its_default(name):
    ap = importlib.import_module(PARSERS[name]).parser()
    formatter = ap._get_formatter()
    for action in ap._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"koi {name} {action.option_strings or action.dest}: no help"
        if action.option_strings and action.default not in (None, False, argparse.SUPPRESS, []):
            shown = formatter._expand_help(action) if action.help else ""
            assert "default" in shown.lower(), f"koi {name} {action.option_strings}: default {action.default!r} not shown"
