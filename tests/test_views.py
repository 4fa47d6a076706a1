"""Test-time views (loop_core.views, wrapper.views): the maps back agree with OpenCV's own turns
and NumPy's mirrors pixel for pixel, the fusion averages what the views agree on, and the
wrapper's prediction over views recovers a part that a biased detector misplaces."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.codec import AngleCodec, o2u
from loop_core.geometry import angle_difference
from loop_core.views import (VIEW_NAMES, check_views, fuse_views, obbs_from_view, view_image,
                             view_size)
from loop_core.wrapper import LoopWrapper, WrapperConfig

W, H = 64, 48


def _spot(image: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(image)
    return np.array([xs[0] + 0.5, ys[0] + 0.5])   # the pixel's centre, continuous coordinates


@pytest.mark.parametrize("name", VIEW_NAMES)
def test_a_pixel_and_a_heading_map_back_to_where_they_were(name):
    tail, head = (10, 7), (30, 19)   # (x, y) pixels of a part's two ends
    frame_tail = np.zeros((H, W), np.uint8)
    frame_tail[tail[1], tail[0]] = 255
    frame_head = np.zeros((H, W), np.uint8)
    frame_head[head[1], head[0]] = 255
    seen_tail, seen_head = _spot(view_image(frame_tail, name)), _spot(view_image(frame_head, name))
    d = seen_head - seen_tail
    in_view = np.array([[*seen_tail, 40.0, 8.0, np.arctan2(d[1], d[0])]])

    back = obbs_from_view(in_view, name, W, H)

    np.testing.assert_allclose(back[0, :2], np.array(tail) + 0.5, atol=1e-9)
    truth = np.arctan2(head[1] - tail[1], head[0] - tail[0])
    assert abs(angle_difference(back[0, 4], truth)) < 1e-9
    np.testing.assert_allclose(back[0, 2:4], [40.0, 8.0])


def test_a_turned_view_has_the_frames_sides_swapped():
    image = np.zeros((H, W, 3), np.uint8)
    assert view_image(image, "rot90").shape == (W, H, 3)
    assert view_image(image, "rot180").shape == (H, W, 3)
    assert view_image(image, "hflip").flags["C_CONTIGUOUS"]
    for name in VIEW_NAMES:  # view_size says what view_image makes
        assert view_size(name, H, W) == view_image(image, name).shape[:2], name


def test_unknown_or_repeated_views_are_errors_that_name_them():
    with pytest.raises(ValueError, match="'rot45'"):
        WrapperConfig(views=["rot45"])
    with pytest.raises(ValueError, match="twice"):
        check_views(["rot90", "rot90"])
    with pytest.raises(ValueError, match="view_iou"):
        WrapperConfig(view_iou=1.5)
    assert WrapperConfig(views=[]).views == ()


def _pred(rows, cls, scores):
    return {"obb": np.asarray(rows, float).reshape(-1, 5), "cls": np.asarray(cls, np.int64),
            "score": np.asarray(scores, float)}


PERIODS = np.array([2 * np.pi, np.pi, 0.0])   # an order-1 part, an order-2 part, a round part


def test_the_views_agreeing_boxes_average_by_score():
    a = _pred([[100, 50, 40, 10, 0.10]], [1], [0.9])
    b = _pred([[104, 50, 44, 10, 0.20]], [1], [0.3])
    fused = fuse_views([a, b], PERIODS)
    assert len(fused["score"]) == 1
    np.testing.assert_allclose(fused["obb"][0], [101, 50, 41, 10, 0.125])
    assert fused["score"][0] == pytest.approx((0.9 + 0.3) / 2)


def test_a_box_one_view_alone_finds_keeps_a_share_of_its_score():
    a = _pred([[100, 50, 40, 10, 0.0], [10, 10, 8, 8, 0.0]], [1, 0], [0.8, 0.6])
    b = _pred([[100, 50, 40, 10, 0.0]], [1], [0.8])
    c = _pred([[100, 50, 40, 10, 0.0]], [1], [0.8])
    fused = fuse_views([a, b, c], PERIODS)
    assert fused["score"] == pytest.approx([0.8, 0.2])
    assert list(fused["cls"]) == [1, 0]


def test_two_parts_at_one_place_or_two_detections_of_one_view_stay_apart():
    a = _pred([[100, 50, 40, 10, 0.0], [100, 50, 40, 10, 0.0]], [1, 0], [0.8, 0.7])
    b = _pred([[100, 50, 40, 10, 0.0]], [0], [0.7])
    fused = fuse_views([a, b], PERIODS)
    assert sorted(fused["cls"].tolist()) == [0, 1]
    assert fused["score"] == pytest.approx([0.7, 0.4])   # the class-0 pair fused, class 1 alone
    one_view = fuse_views([_pred([[0, 0, 9, 9, 0.0], [1, 0, 9, 9, 0.0]], [2, 2], [0.5, 0.4])],
                          PERIODS)
    assert len(one_view["score"]) == 2


def test_a_member_a_quarter_turn_or_a_half_turn_off_is_the_same_rectangle():
    keeper = _pred([[100, 50, 40, 10, 0.1]], [0], [0.9])
    quarter = _pred([[100, 50, 10, 40, 0.1 + np.pi / 2 + 0.02]], [0], [0.9])   # sides swapped
    flipped = _pred([[100, 50, 40, 10, 0.1 + np.pi - 0.02]], [0], [0.9])     # heading reversed
    fused = fuse_views([keeper, quarter, flipped], PERIODS)
    np.testing.assert_allclose(fused["obb"][0], [100, 50, 40, 10, 0.1], atol=1e-12)
    round_part = fuse_views([_pred([[5, 5, 9, 9, 1.0]], [2], [0.9]),
                             _pred([[7, 5, 9, 9, 2.0]], [2], [0.1])], PERIODS)
    np.testing.assert_allclose(round_part["obb"][0], [5.2, 5, 9, 9, 1.0])


# -- the wrapper over views, with a detector that sees a bright bar --------------------------

CODEC = AngleCodec(1, step_deg=10, symmetry=[1])


def _bar_image(obb) -> np.ndarray:
    import cv2

    from loop_core.geometry import obb_to_corners

    image = np.zeros((240, 320, 3), np.uint8)
    corners = obb_to_corners(np.asarray([obb], float))[0]
    cv2.fillPoly(image, [np.round(corners - 0.5).astype(np.int32)], (255, 255, 255))
    head = corners[1:3].mean(0)                       # a mark at the part's head end
    cv2.circle(image, tuple(np.round(head - 0.5).astype(int).tolist()), 3, (0, 0, 255), -1)
    return image


def _biased_detector(shift_px: float):
    """Finds the bar (its AABB and its heading from the bright pixels and the red mark), then
    places the box ``shift_px`` to the right of the image it is given: a bias in the view's
    own pixels, as a detector's is."""
    def detect(images):
        out = []
        for image in images:
            ys, xs = np.nonzero(image[..., 1] > 128)
            ry, rx = np.nonzero((image[..., 2] > 128) & (image[..., 1] < 128))
            centre = np.array([xs.mean(), ys.mean()]) + 0.5
            heading = np.arctan2(ry.mean() + 0.5 - centre[1], rx.mean() + 0.5 - centre[0])
            box = np.array([[xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0]])
            box[:, [0, 2]] += shift_px
            _, expanded = o2u(np.array([[*centre, 60, 12, heading]]), np.array([0]), CODEC)
            out.append((box, expanded, np.array([0.9])))
        return out
    return detect


def test_the_views_cancel_a_detectors_bias_and_keep_the_heading():
    truth = np.array([160.0, 120.0, 90.0, 18.0, np.deg2rad(30.0)])
    image = _bar_image(truth)
    wrapper = LoopWrapper(CODEC, [5.0], {"shape_modes": False})
    detect = _biased_detector(3.0)

    alone = wrapper.predict_views([image], detect, views=())[True][0]
    turned = wrapper.predict_views([image], detect)[True][0]   # the config's: the three turns

    assert WrapperConfig().views == ("rot90", "rot180", "rot270")
    assert len(turned["score"]) == 1 and turned["score"][0] == pytest.approx(0.9)
    error_alone = np.linalg.norm(alone["obb"][0, :2] - truth[:2])
    error_turned = np.linalg.norm(turned["obb"][0, :2] - truth[:2])
    assert error_alone > 2.5
    assert error_turned < 0.6
    assert abs(angle_difference(turned["obb"][0, 4], truth[4])) < np.deg2rad(6.0)
    aabb, expanded = o2u(turned["obb"], turned["cls"], CODEC)
    np.testing.assert_allclose(turned["aabb"], aabb)
    assert turned["expanded"].tolist() == expanded.tolist()


def test_the_score_floor_holds_for_the_fused_scores():
    wrapper = LoopWrapper(CODEC, [5.0], {"shape_modes": False, "score_threshold": 0.1})
    seen = [_pred([[100, 50, 40, 10, 0.0], [10, 10, 40, 10, 0.0]], [0, 0], [0.8, 0.3])]
    seen += [_pred([[100, 50, 40, 10, 0.0]], [0], [0.8])] * 3
    fused = wrapper.fuse_views(seen)
    assert fused["score"].tolist() == [0.8]      # the lone 0.3 is 0.075 over four views
