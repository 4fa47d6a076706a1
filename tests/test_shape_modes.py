"""The shapes of a class's labelled boxes (loop_core.shape_modes) and the u2o fit that picks one
per box (loop_core.codec.fit_obbs_modes), in the wrapper and in a trained checkpoint."""

import numpy as np
import pytest

from loop_core.codec import AngleCodec, fit_obbs, fit_obbs_modes
from loop_core.geometry import obb_to_aabb
from loop_core.shape_modes import ShapeModes, estimate_modes
from loop_core.wrapper import LoopWrapper


def _jittered(ratio, n, rng, jitter=0.03):
    return ratio * np.exp(rng.normal(0.0, jitter, n))


def test_a_rigid_part_keeps_its_class_table_ratio():
    rng = np.random.default_rng(0)
    modes, shares = estimate_modes(_jittered(3.0, 400, rng), table_ratio=3.1)
    assert modes.tolist() == [3.1] and shares.tolist() == [1.0]


def test_two_kinds_of_one_class_give_two_modes_with_their_shares():
    rng = np.random.default_rng(1)
    ratios = np.concatenate([_jittered(1.2, 120, rng), _jittered(4.5, 180, rng)])
    modes, shares = estimate_modes(ratios, table_ratio=2.0)
    assert len(modes) == 2
    assert np.allclose(modes, [1.2, 4.5], rtol=0.03)
    assert np.allclose(shares, [0.4, 0.6], atol=1e-9)


@pytest.mark.parametrize("case", ["few boxes", "rare outliers", "close shapes"])
def test_what_is_not_a_second_shape_stays_one(case):
    rng = np.random.default_rng(2)
    if case == "few boxes":  # 8 boxes cannot show two shapes
        ratios = np.concatenate([_jittered(1.2, 4, rng), _jittered(4.5, 4, rng)])
    elif case == "rare outliers":  # 5% odd labels are noise
        ratios = np.concatenate([_jittered(3.0, 380, rng), _jittered(9.0, 20, rng)])
    else:  # 10% apart: one part's label jitter
        ratios = np.concatenate([_jittered(3.0, 200, rng, 0.01), _jittered(3.3, 200, rng, 0.01)])
    modes, _ = estimate_modes(ratios, table_ratio=3.0)
    assert modes.tolist() == [3.0]


def test_bad_ratios_are_refused():
    with pytest.raises(ValueError, match="positive"):
        estimate_modes([1.0, -2.0], 1.0)


def test_modes_from_labels_round_trip_through_a_checkpoint_state():
    rng = np.random.default_rng(3)
    n = 200
    ratio = np.where(np.arange(n) < 80, 1.2, 4.5) * np.exp(rng.normal(0, 0.02, n))
    h = rng.uniform(20, 40, n)
    obbs = np.column_stack([np.zeros(n), np.zeros(n), ratio * h, h, rng.uniform(0, 6, n)])
    classes = np.zeros(n, np.int64)
    # class 1: a rigid part; class 2: no labelled box at all
    obbs = np.vstack([obbs, [[0, 0, 60, 20, 0.0]] * 30])
    classes = np.concatenate([classes, np.ones(30, np.int64)])
    modes = ShapeModes.from_labels([2.0, 3.0, 1.5], obbs, classes)
    assert modes.counts.tolist() == [2, 1, 1]
    assert modes.ratios[1, 0] == 3.0 and modes.ratios[2, 0] == 1.5
    again = ShapeModes.from_state(modes.to_state(), 3)
    assert np.array_equal(again.ratios, modes.ratios) and np.array_equal(again.shares, modes.shares)
    with pytest.raises(ValueError, match="3 classes for 2"):
        ShapeModes.from_state(modes.to_state(), 2)
    with pytest.raises(ValueError, match="summing to 1"):
        ShapeModes.from_state({"ratios": [[1.0, 2.0]], "shares": [[0.5, 0.6]]}, 1)
    with pytest.raises(ValueError, match="expected"):
        ShapeModes.from_state({"ratios": [[1.0]]}, 1)


def _boxes_of(obbs):
    return obb_to_aabb(np.asarray(obbs, float))


def test_each_box_takes_the_shape_its_aabb_shows():
    # two exact boxes of one class at 20 degrees: a slim one (6:1) and a stubby one (1.5:1)
    obbs = np.array([[100.0, 100.0, 300.0, 50.0, np.radians(20)],
                     [300.0, 200.0, 120.0, 80.0, np.radians(20)]])
    boxes, thetas = _boxes_of(obbs), obbs[:, 4]
    ratios, shares = np.array([[1.5, 6.0]] * 2), np.array([[0.5, 0.5]] * 2)
    fitted = fit_obbs_modes(boxes, thetas, ratios, shares)
    assert np.allclose(fitted, obbs, atol=1e-6)
    # one ratio between the two (the class's median) fits neither
    one = fit_obbs(boxes, thetas, np.full(2, 3.0))
    assert np.abs(one[:, 2:4] - obbs[:, 2:4]).max() > 5.0


def test_at_45_degrees_the_commoner_shape_wins_and_a_padded_mode_never_does():
    obb = np.array([[100.0, 100.0, 200.0, 50.0, np.pi / 4]])  # 4:1 at 45 degrees
    boxes = _boxes_of(obb)
    rare_is_right = fit_obbs_modes(boxes, obb[:, 4], [[4.0, 1.5]], [[0.2, 0.8]])
    common_is_right = fit_obbs_modes(boxes, obb[:, 4], [[4.0, 1.5]], [[0.8, 0.2]])
    assert common_is_right[0, 2] / common_is_right[0, 3] == pytest.approx(4.0, rel=1e-6)
    assert rare_is_right[0, 2] / rare_is_right[0, 3] == pytest.approx(1.5, rel=1e-6)
    padded = fit_obbs_modes(boxes, obb[:, 4], [[1.5, 4.0]], [[1.0, 0.0]])
    assert padded[0, 2] / padded[0, 3] == pytest.approx(1.5, rel=1e-6)


def test_one_mode_is_exactly_fit_obbs_and_bad_input_is_refused():
    rng = np.random.default_rng(4)
    obbs = np.column_stack([rng.uniform(50, 500, 20), rng.uniform(50, 400, 20),
                            rng.uniform(40, 200, 20), rng.uniform(10, 40, 20),
                            rng.uniform(0, 2 * np.pi, 20)])
    boxes = _boxes_of(obbs) + rng.normal(0, 2, (20, 4))
    boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
    r = rng.uniform(1.5, 5, 20)
    assert np.array_equal(fit_obbs_modes(boxes, obbs[:, 4], r[:, None], np.ones((20, 1))),
                          fit_obbs(boxes, obbs[:, 4], r))
    with pytest.raises(ValueError, match="shape"):
        fit_obbs_modes(boxes, obbs[:, 4], r[:, None], np.ones((19, 1)))
    with pytest.raises(ValueError, match="share > 0"):
        fit_obbs_modes(boxes, obbs[:, 4], np.ones((20, 2)), np.zeros((20, 2)))
    with pytest.raises(ValueError, match="box_noise"):
        fit_obbs_modes(boxes, obbs[:, 4], r[:, None], np.ones((20, 1)), box_noise=0)


def _wrapper(shape_modes_option):
    codec = AngleCodec(1, step_deg=10, symmetry=[2])
    modes = ShapeModes.from_lists([[1.5, 6.0]], [[0.5, 0.5]])
    return codec, LoopWrapper(codec, [3.0], {"shape_modes": shape_modes_option, "refine": False},
                              shape_modes=modes)


@pytest.mark.parametrize("option", [True, False])
def test_the_wrapper_decodes_with_the_shapes_unless_told_not_to(option):
    codec, wrapper = _wrapper(option)
    obb = np.array([[100.0, 100.0, 300.0, 50.0, np.radians(20)]])
    label = codec.encode(np.array([0]), obb[:, 4])
    pred = wrapper.decode(_boxes_of(obb), label, np.array([0.9]))
    ratio = pred["obb"][0, 2] / pred["obb"][0, 3]
    if option:
        assert ratio == pytest.approx(6.0, rel=1e-6)
    else:
        assert abs(ratio - 6.0) > 0.5


def test_the_wrapper_refuses_modes_of_another_class_count():
    codec = AngleCodec(2, step_deg=10)
    with pytest.raises(ValueError, match="1 classes for a codec of 2"):
        LoopWrapper(codec, [1.0, 2.0], shape_modes=ShapeModes.single([1.0]))
