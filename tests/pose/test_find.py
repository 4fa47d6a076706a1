"""The whole-view template search (loop_core.pose.find): a part found anywhere in a frame at any
heading, with no detection to start from; nothing accepted where the part is not."""

import numpy as np
import pytest

from loop_core.geometry import angle_difference
from loop_core.pose.find import find_part
from loop_core.pose.stage import PoseConfig, PoseRefiner

from tests.pose.test_pose import clutter, errors, plain, printed, render  # noqa: F401  (fixtures)


def _anywhere(seed):
    rng = np.random.default_rng(seed)
    return rng, np.array([rng.uniform(60, 260), rng.uniform(50, 190), 95.0, 38.0,
                          rng.uniform(0, 2 * np.pi)])


@pytest.mark.parametrize("kind", ["print", "plain"])
@pytest.mark.parametrize("seed", [100, 101, 102])
def test_finds_the_part_anywhere_at_any_heading(kind, seed, printed, plain):
    tex, template, _ = printed if kind == "print" else plain
    rng, true = _anywhere(seed)
    found = find_part(template, render(tex, true, rng), 95.0)
    assert found[0]["ok"], found[0]
    centre, heading, iou = errors(found[0]["obb"], true)
    assert centre < 1.0 and heading < 1.0 and iou > 0.95, (centre, heading, iou)
    assert [f["ncc"] for f in found] == sorted((f["ncc"] for f in found), reverse=True)


def test_a_printed_part_stands_out_of_clutter(printed):
    """On the same clutter, the printed part's fit correlates far above the best place of a
    frame without it (which a stricter threshold than the pose stage's refuses)."""
    tex, template, _ = printed
    rng, true = _anywhere(7)
    there = find_part(template, render(tex, true, rng), 95.0, min_ncc=0.6)[0]
    empty = find_part(template, clutter(np.random.default_rng(7)), 95.0, min_ncc=0.6)[0]
    assert there["ok"] and there["ncc"] > 0.85
    assert not empty["ok"] and empty["ncc"] < there["ncc"] - 0.3


def test_wrong_size_is_refused(printed):
    """The expected length is part of the test: the right part at 1.6 times the size fails."""
    tex, template, _ = printed
    rng, true = _anywhere(3)
    image = render(tex, true, rng)
    assert not any(f["ok"] for f in find_part(template, image, 95.0 * 1.6, max_scale=1.2))


def test_symmetric_and_round_parts(plain):
    """Order 2: headings over half a turn, the fit within the period; order 0: one heading,
    no rotation (the heading of the result is 0)."""
    tex, template, _ = plain
    rng, true = _anywhere(11)
    true[4] = 0.6  # within the first half turn: this test part's ends differ, a real order-2 part's do not
    image = render(tex, true, rng)
    sym = find_part(template, image, 95.0, symmetry=2)[0]
    assert sym["ok"] and abs(angle_difference(sym["obb"][4], true[4], np.pi)) < np.radians(1.0)
    assert 0 <= sym["obb"][4] < 2 * np.pi
    round_ = find_part(template, image, 95.0, symmetry=0)
    assert all(f["obb"][4] == pytest.approx(0.0) or f["obb"][4] == pytest.approx(2 * np.pi)
               for f in round_)
    with pytest.raises(ValueError, match="length_px"):
        find_part(template, image, 0.0)


def test_the_refiner_finds_with_its_own_tests(printed):
    """``PoseRefiner.find``: the stage's min_ncc unless given, ``[]`` for a part with no
    template."""
    tex, template, _ = printed
    rng, true = _anywhere(5)
    image = render(tex, true, rng)
    refiner = PoseRefiner([template, None], [1, 1], PoseConfig(min_ncc=0.35))
    assert refiner.find(image, 0, 95.0)[0]["ok"]
    assert not refiner.find(image, 0, 95.0, min_ncc=0.999)[0]["ok"]
    assert refiner.find(image, 1, 95.0) == []
