"""The README cannot rot: its plugin example is the fixture plugin the suite installs and runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_gives_the_two_commands():
    assert "make demo" in README and "make test" in README


def test_readme_plugin_example_is_the_fixture_plugin():
    blocks = re.findall(r"<!-- file: (\S+) -->\n```\w*\n(.*?)```", README, flags=re.S)
    assert len(blocks) >= 2, "the README's plugin example is missing"
    for path, body in blocks:
        assert (ROOT / path).read_text().rstrip() == body.rstrip(), (
            f"README block for {path} differs from the file: update one of them")


def test_readme_lists_every_command():
    from loop_core import commands

    for name in commands.available():
        assert f"`loop {name}" in README, f"README's command tour lacks `loop {name}`"
