"""The LOOP wrapper: bin-aware NMS, angle refinement, the paper's per-expanded-class mode."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.codec import AngleCodec, o2u
from loop_core.geometry import iou_matrix
from loop_core.geometry import greedy_nms
from loop_core.wrapper import LoopWrapper, WrapperConfig, circular_mean

DEG = np.pi / 180.0


def make(nms="per_base_class", refine=True, symmetry=None):
    codec = AngleCodec(2, step_deg=10.0, symmetry=symmetry)
    return LoopWrapper(codec, [2.0, 1.0], WrapperConfig(nms=nms, refine=refine, score_threshold=0.0))


def detections_of(wrapper, obb, cls, bins_offset=(0,), scores=(0.9,)):
    """Detector-like output: one object seen in several neighbouring bins."""
    aabb, expanded = o2u(np.asarray([obb]), np.asarray([cls]), wrapper.codec)
    boxes = np.repeat(aabb, len(bins_offset), axis=0)
    labels = expanded[0] + np.asarray(bins_offset)
    return boxes, labels, np.asarray(scores, dtype=float)


def test_one_part_in_two_neighbouring_bins_survives_once():
    w = make()
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 40 * DEG], 0, (0, 1), (0.9, 0.8))
    out = w.decode(boxes, labels, scores)
    assert len(out["obb"]) == 1 and out["cls"][0] == 0


def test_paper_mode_keeps_the_duplicate():
    w = make(nms="per_expanded_class", refine=False)
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 40 * DEG], 0, (0, 1), (0.9, 0.8))
    out = w.decode(boxes, labels, scores)
    assert len(out["obb"]) == 2


def test_refinement_moves_the_angle_between_bins():
    w = make()
    # bins 4 (40 deg) and 5 (50 deg) with equal scores: the refined heading is 45 deg
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 40 * DEG], 0, (0, 1), (0.5, 0.5))
    out = w.decode(boxes, labels, scores)
    assert out["obb"][0, 4] == pytest.approx(45 * DEG, abs=1e-6)
    no_refine = make(refine=False).decode(boxes, labels, scores)
    assert no_refine["obb"][0, 4] == pytest.approx(40 * DEG, abs=1e-6)


def test_refinement_wraps_around_zero():
    w = make()
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 0.0], 0, (0, 35), (0.5, 0.5))
    out = w.decode(boxes, labels, scores)
    theta = out["obb"][0, 4]
    assert min(theta, 2 * np.pi - theta) == pytest.approx(5 * DEG, abs=1e-6)


def test_far_bins_do_not_take_part_in_refinement():
    w = make()
    # bin 0 and bin 18 (a half turn): the suppressed half-turned one must not bend the angle
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 0.0], 0, (0, 18), (0.9, 0.8))
    out = w.decode(boxes, labels, scores)
    assert len(out["obb"]) == 1 and out["obb"][0, 4] == pytest.approx(0.0, abs=1e-9)


def test_different_parts_never_suppress_each_other():
    w = make()
    b0, l0, s0 = detections_of(w, [100, 100, 60, 30, 0.0], 0)
    b1, l1, s1 = detections_of(w, [100, 100, 40, 40, 0.0], 1)
    out = w.decode(np.vstack([b0, b1]), np.concatenate([l0, l1]), np.concatenate([s0, s1]))
    assert sorted(out["cls"].tolist()) == [0, 1]


def test_decode_recovers_the_obb():
    w = make()
    truth = np.array([[200.0, 150.0, 80.0, 40.0, 120 * DEG]])
    boxes, labels, scores = detections_of(w, truth[0], 0)
    out = w.decode(boxes, labels, scores)
    assert iou_matrix(out["obb"], truth)[0, 0] > 0.99


def test_empty_input():
    out = make().decode(np.zeros((0, 4)), np.zeros(0, int), np.zeros(0))
    assert out["obb"].shape == (0, 5) and out["cls"].shape == (0,)


def test_greedy_nms_owner_and_order():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    keep, owner = greedy_nms(boxes, np.array([0.5, 0.9, 0.7]), 0.5, np.zeros(3, int))
    assert keep.tolist() == [1, 2]
    assert owner.tolist() == [1, 1, 2]


def test_circular_mean_weights():
    assert circular_mean(np.array([0.0, np.pi / 2]), np.array([1.0, 1.0]), 2 * np.pi) == \
        pytest.approx(np.pi / 4)
    r = circular_mean(np.array([0.1, np.pi - 0.1]), np.array([1.0, 1.0]), np.pi)
    assert min(r, np.pi - r) == pytest.approx(0.0, abs=1e-9)  # modulo the period pi
    assert circular_mean(np.array([0.0, 1.0]), np.array([3.0, 1.0]), 2 * np.pi) < 0.5


def test_bad_nms_mode_is_an_error():
    with pytest.raises(ValueError, match="wrapper.nms must be one of"):
        WrapperConfig(nms="soft")


def test_noisy_or_score_combines_neighbouring_bins():
    codec = AngleCodec(2, step_deg=10.0)
    w = LoopWrapper(codec, [2.0, 1.0], WrapperConfig(score="noisy_or", score_threshold=0.0))
    boxes, labels, scores = detections_of(w, [100, 100, 60, 30, 40 * DEG], 0, (0, 1, 18),
                                          (0.5, 0.5, 0.4))
    out = w.decode(boxes, labels, scores)
    # bins 4 and 5 combine (1 - 0.5 * 0.5); the half-turned bin 22 is too far to count
    assert len(out["obb"]) == 1 and out["score"][0] == pytest.approx(0.75)
    plain = make().decode(boxes, labels, scores)
    assert plain["score"][0] == pytest.approx(0.5)


def test_bad_score_mode_is_an_error():
    with pytest.raises(ValueError, match="wrapper.score must be one of"):
        WrapperConfig(score="sum")


@pytest.mark.parametrize("box_angle", [False, True])
def test_box_angle_fits_an_elongated_parts_heading_to_its_box(box_angle):
    """``box_angle``: a 8:1 part at 124 degrees seen in the 120-degree bin alone decodes at 120
    degrees (IoU < 0.8); with the heading fitted to its AABB, within a degree of 124 (the prior
    of half a step keeps some pull; IoU > 0.9). A round part's heading is never fitted."""
    codec = AngleCodec(2, step_deg=10.0, symmetry=[1, 0])
    w = LoopWrapper(codec, [8.0, 1.0], WrapperConfig(score_threshold=0.0, box_angle=box_angle))
    truth = np.array([[200.0, 150.0, 320.0, 40.0, 124 * DEG]])
    boxes, labels, scores = detections_of(w, truth[0], 0)
    out = w.decode(boxes, labels, scores)
    iou = iou_matrix(out["obb"], truth)[0, 0]
    if box_angle:
        assert abs(out["obb"][0, 4] - 124 * DEG) < 1.0 * DEG and iou > 0.9
    else:
        assert out["obb"][0, 4] == pytest.approx(120 * DEG) and iou < 0.8
    disc = np.array([[100.0, 100.0, 50.0, 50.0, 0.0]])
    boxes, labels, scores = detections_of(w, disc[0], 1)
    assert w.decode(boxes, labels, scores)["obb"][0, 4] == 0.0
