"""The README and the plugin page cannot rot: the README is a newcomer's page (short, its links
resolve, every command named), and docs/plugins.md's plugin example is the fixture plugin the
suite installs and runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PLUGINS = ROOT / "docs" / "plugins.md"


def test_readme_gives_the_two_commands():
    assert "make demo" in README and "make test" in README


def test_readme_is_a_newcomers_page():
    assert len(README.splitlines()) <= 200, "README.md is a newcomer's page: reference goes to docs/"
    assert "(docs/plugins.md)" in README, "README must point at the plugin page"


def test_plugin_page_example_is_the_fixture_plugin():
    blocks = re.findall(r"<!-- file: (\S+) -->\n```\w*\n(.*?)```", PLUGINS.read_text(), flags=re.S)
    assert len(blocks) >= 2, "docs/plugins.md's plugin example is missing"
    for path, body in blocks:
        assert (ROOT / path).read_text().rstrip() == body.rstrip(), (
            f"docs/plugins.md block for {path} differs from the file: update one of them")


def test_readme_and_plugin_page_links_resolve():
    for doc in (ROOT / "README.md", PLUGINS):
        for target in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (doc.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{doc.name} links to {target}, which does not exist"


def test_readme_lists_every_command():
    from loop_core import commands

    for name in commands.available():
        assert f"`loop {name}" in README, f"README's command tour lacks `loop {name}`"
