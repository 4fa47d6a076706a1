"""The README and the pages it sends a newcomer to cannot rot: the README is a newcomer's page
(short, its links resolve, every command named), docs/plugins.md's plugin example is the fixture
plugin the suite installs and runs, and docs/formats.md's OpenCV recipe gives LOOP's boxes (the
README's ONNX recipe runs in tests/test_api.py)."""

from __future__ import annotations

import re

import numpy as np

from tests import ROOT

README = (ROOT / "README.md").read_text()
PLUGINS = ROOT / "docs" / "plugins.md"
FORMATS = (ROOT / "docs" / "formats.md").read_text()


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


def test_the_documented_opencv_recipe_gives_loop_boxes():
    """The formats doc's recipe (OpenCV pixel centres at whole numbers -> +0.5) on masks whose
    pixels are exactly those of a known part: the shifted box is the closer one."""
    import math

    import cv2

    from loop_core.geometry import iou_matrix

    recipe = re.search(r"# from OpenCV.*?\n```", FORMATS, re.S).group(0).rstrip("`")
    for truth in ([100.3, 80.7, 60, 24, 0.4], [100, 80, 40, 20, 1.2], [101, 79, 30, 30, 2.5]):
        cx, cy, w, h, t = truth
        xs, ys = np.meshgrid(np.arange(200) + 0.5, np.arange(160) + 0.5)  # LOOP pixel centres
        u = (xs - cx) * np.cos(t) + (ys - cy) * np.sin(t)
        v = -(xs - cx) * np.sin(t) + (ys - cy) * np.cos(t)
        mask = ((np.abs(u) <= w / 2) & (np.abs(v) <= h / 2)).astype(np.uint8)
        scope = {"cv2": cv2, "math": math, "mask": mask}
        exec(recipe, scope)
        shifted = iou_matrix(np.array([scope["obb"]]), np.array([truth]))[0, 0]
        raw = iou_matrix(np.array([[scope["cx"], scope["cy"], scope["w"], scope["h"],
                                    math.radians(scope["angle"])]]), np.array([truth]))[0, 0]
        assert shifted > 0.98 and shifted > raw + 0.02
