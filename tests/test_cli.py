"""The `loop` console script."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from loop_core import commands
from loop_core.cli import main

LOOP = Path(sys.executable).parent / "loop"


def test_help_lists_exactly_the_commands_that_exist(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.split("commands:", 1)[1].splitlines()
              if line.startswith("  ")]
    assert listed == list(commands.available())
    assert "plugins" in listed and "train" in listed


def test_unknown_command_exits_2(capsys):
    assert main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err


def test_unknown_detector_exits_nonzero_and_names_the_available_ones():
    out = subprocess.run([str(LOOP), "train", "detector=no_such_detector"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "unknown detector 'no_such_detector'" in out.stderr
    assert "Available detectors:" in out.stderr
    assert "loop.plugins" in out.stderr  # says how a plugin is installed


def test_plugins_command_runs():
    out = subprocess.run([str(LOOP), "plugins"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
