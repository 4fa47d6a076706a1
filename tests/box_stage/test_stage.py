"""loop_core.box_stage.stage: the stage's state, its refusals, and what it does to boxes."""

import numpy as np
import pytest
import torch

from loop_core.box_stage.crops import MIRROR_SIGNS, crops
from loop_core.box_stage.net import BoxNet
from loop_core.box_stage.stage import BoxConfig, BoxStage, state_problem


def random_stage(seed=0, classes=0, **config) -> BoxStage:
    torch.manual_seed(seed)
    net = BoxNet(classes)
    with torch.no_grad():  # an untrained net's outputs, made large enough to move boxes
        net.out.weight.mul_(20.0)
    return BoxStage(net, config)


def textured(seed=0, shape=(240, 320, 3)):
    return np.random.default_rng(seed).integers(0, 255, shape, dtype=np.uint8)


def test_the_state_round_trips_and_gives_the_same_boxes():
    stage = random_stage()
    state = stage.state()
    assert set(state) == {"version", "crop", "classes", "weights", "record"}
    again = BoxStage.from_state(state)
    image = textured()
    boxes = np.array([[160.0, 120, 90, 30, 0.4], [80.0, 60, 40, 20, -2.0]])
    np.testing.assert_array_equal(stage.refine_boxes(image, boxes),
                                  again.refine_boxes(image, boxes))


@pytest.mark.parametrize("mutate, problem", [
    (lambda s: s.update(version=7), "version 7"),
    (lambda s: s.update(crop=[64, 64]), "crops of"),
    (lambda s: s.pop("weights"), "no weights"),
    (lambda s: s["weights"].pop("out.bias"), "not the box stage's network"),
    (lambda s: s["weights"].update({"out.weight": torch.zeros(3, 3)}), "not the box stage's network"),
    (lambda s: s["weights"]["out.bias"].fill_(float("nan")), "not finite"),
])
def test_a_state_that_is_not_the_stage_s_is_refused(mutate, problem):
    state = random_stage().state()
    mutate(state)
    with pytest.raises(ValueError, match=problem):
        BoxStage.from_state(state)
    assert state_problem([1, 2]) == "is a list, not a mapping"


def test_a_net_that_says_stay_leaves_the_boxes_and_a_degenerate_box_is_never_moved():
    stage = random_stage()
    with torch.no_grad():
        stage.net.out.weight.zero_()
        stage.net.out.bias.zero_()
    image = textured()
    boxes = np.array([[160.0, 120, 90, 30, 0.4], [100.0, 100, 0, 30, 0.0],
                      [50.0, 50, 20, 10, np.nan]])
    np.testing.assert_allclose(stage.refine_boxes(image, boxes)[:2], boxes[:2], atol=1e-12)
    moved = random_stage().refine_boxes(image, boxes)
    assert not np.allclose(moved[0], boxes[0])
    np.testing.assert_array_equal(moved[1], boxes[1])
    assert np.isnan(moved[2, 4])


def test_the_mirrored_reads_make_the_answer_mirror_with_the_crop():
    """With ``mirrors`` the deltas of a crop mirrored left-right are its own times
    ``MIRROR_SIGNS["x"]`` (and so on), whatever the network: the four reads average over them."""
    image = textured(3)
    batch = crops(image, np.array([[160.0, 120, 120, 40, 0.3], [100.0, 90, 60, 30, 2.0]]))
    stage = random_stage(1)
    d = stage.read(batch)[0]
    for key, flipped in (("x", batch[:, :, ::-1]), ("y", batch[:, ::-1]), ("xy", batch[:, ::-1, ::-1])):
        np.testing.assert_allclose(stage.read(np.ascontiguousarray(flipped))[0], d * MIRROR_SIGNS[key],
                                   atol=1e-5)
    plain = random_stage(1, mirrors=False).read(batch)[0]
    assert not np.allclose(plain, d)


def test_the_heading_s_end_is_kept():
    boxes = np.array([[160.0, 120, 120, 40, 0.3], [160.0, 120, 120, 40, 0.3 + np.pi]])
    moved = random_stage(2, iterations=3).refine_boxes(textured(4), boxes)
    for before, after in zip(boxes[:, 4], moved[:, 4]):
        assert abs(after - before) < np.pi / 2


def test_options_are_checked():
    assert BoxConfig.from_mapping({}) == BoxConfig()
    with pytest.raises(ValueError, match="unknown box stage option"):
        BoxConfig.from_mapping({"iteration": 2})
    with pytest.raises(ValueError, match="boxes.iterations"):
        BoxConfig.from_mapping({"iterations": 0})
    with pytest.raises(ValueError, match="boxes.enabled"):
        BoxConfig.from_mapping({"enabled": "yes"})


def test_the_wrapper_moves_only_the_boxes_a_prediction_can_output():
    """``boxes.min_score``: a detection scoring less keeps the detector's box; ``loop predict``
    raises it to its threshold (``refine_only_output``), never lowers it."""
    import types

    from loop_core.commands.predict import refine_only_output
    from loop_core.kit.testing import toy_classes
    from loop_core.model_io import make_codec, make_wrapper

    classes = toy_classes("pair")
    codec = make_codec(classes, {"angle_step": 30})
    wrapper = make_wrapper(classes, codec, {"boxes": {"min_score": 0.5}, "views": []})
    wrapper.attach_boxes(random_stage(4).state())
    image = textured(5, (96, 128, 3))
    raw = (np.array([[20.0, 20, 60, 44], [70, 40, 110, 80]]), np.array([0, 1]), np.array([0.9, 0.2]))
    own, moved = wrapper.decode(*raw), wrapper.decode(*raw, image=image)
    assert not np.allclose(moved["obb"][0], own["obb"][0])
    np.testing.assert_array_equal(moved["obb"][1], own["obb"][1])
    predictor = types.SimpleNamespace(box_stage=wrapper.boxes, pose_refiner=None)
    refine_only_output(predictor, 0.7)
    assert wrapper.boxes.config.min_score == 0.7
    refine_only_output(predictor, 0.3)
    assert wrapper.boxes.config.min_score == 0.7
    with pytest.raises(ValueError, match="boxes.min_score"):
        BoxConfig.from_mapping({"min_score": 2})
    with pytest.raises(ValueError, match="boxes.class_weight"):
        BoxConfig.from_mapping({"class_weight": -1})


def test_the_class_head_s_probability_is_the_mean_of_the_mirrored_reads_and_round_trips():
    stage = random_stage(7, classes=3)
    image = textured(8)
    boxes = np.array([[160.0, 120, 90, 30, 0.4], [80.0, 60, 40, 20, -2.0]])
    moved, p = stage.refine(image, boxes, np.array([2, 0]))
    batch = crops(image, boxes)
    x = torch.as_tensor(batch).permute(0, 3, 1, 2).sub(128).div(64)
    with torch.no_grad():
        mean = sum(torch.softmax(stage.net(x.flip(d) if d else x)[:, 5:].double(), 1)
                   for d in (None, [3], [2], [2, 3])) / 4
    np.testing.assert_allclose(p, [mean[0, 2].item(), mean[1, 0].item()], rtol=1e-6)
    np.testing.assert_allclose(moved, stage.refine_boxes(image, boxes))
    again = BoxStage.from_state(stage.state())
    assert again.num_classes == 3
    np.testing.assert_allclose(again.refine(image, boxes, np.array([2, 0]))[1], p)
    assert random_stage().refine(image, boxes, np.array([0, 0]))[1] is None  # no class head
    state = stage.state()
    state["classes"] = -1
    with pytest.raises(ValueError, match="classes=-1"):
        BoxStage.from_state(state)
