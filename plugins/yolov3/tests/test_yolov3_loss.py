"""Decoding, target assignment and post-processing of the YOLOv3 head (pure tensor functions)."""

import pytest
import torch

from loop_yolov3.loss import assign_targets, decode_boxes, yolo_loss
from loop_yolov3.postprocess import select_detections

ANCHORS = torch.tensor([[10.0, 10.0], [20.0, 40.0],      # stride 8
                        [50.0, 50.0], [100.0, 60.0]])    # stride 16


def test_decode_zero_outputs_are_anchors_at_cell_centres():
    p = torch.zeros(1, 2, 2, 3, 5)
    boxes = decode_boxes(p, 8, ANCHORS[:2])
    assert boxes.shape == (1, 2, 2, 3, 4)
    # cell (gy=1, gx=2): centre (2.5*8, 1.5*8) = (20, 12); anchor 1 is 20x40
    torch.testing.assert_close(boxes[0, 1, 1, 2], torch.tensor([10.0, -8.0, 30.0, 32.0]))


def test_assignment_picks_best_anchor_across_scales_and_the_centre_cell():
    targets = [{"boxes": torch.tensor([[40.0, 30.0, 90.0, 78.0]]), "labels": torch.tensor([2])},
               {"boxes": torch.tensor([[0.0, 0.0, 10.0, 10.0], [100.0, 100.0, 120.0, 140.0]]),
                "labels": torch.tensor([0, 1])}]
    out = assign_targets(targets, ANCHORS, (8, 16), [(20, 20), (10, 10)])
    # image 0's 50x48 box matches the 50x50 anchor: stride 16, anchor 0, centre (65, 54) -> cell (3, 4)
    assert out[1]["index"].tolist() == [[0, 0, 3, 4]]
    assert out[1]["labels"].tolist() == [2]
    # image 1: 10x10 -> stride 8 anchor 0, cell (0, 0); 20x40 -> stride 8 anchor 1, cell (15, 13)
    assert sorted(out[0]["index"].tolist()) == [[1, 0, 0, 0], [1, 1, 15, 13]]


def test_two_targets_on_one_prediction_keep_one():
    t = [{"boxes": torch.tensor([[0.0, 0.0, 10.0, 10.0], [1.0, 1.0, 11.0, 11.0]]),
          "labels": torch.tensor([0, 1])}]
    out = assign_targets(t, ANCHORS, (8, 16), [(4, 4), (2, 2)])
    assert len(out[0]["labels"]) == 1 and len(out[1]["labels"]) == 0


def test_loss_terms_finite_and_zero_box_loss_for_a_perfect_box():
    p8, p16 = torch.zeros(1, 2, 4, 4, 5), torch.zeros(1, 2, 2, 2, 5)
    c8, c16 = torch.zeros(1, 1, 4, 4, 3), torch.zeros(1, 1, 2, 2, 3)  # shared class head
    # the target is exactly anchor 0 of stride 8 centred on cell (1, 1): sigmoid(0) = 0.5
    target = [{"boxes": torch.tensor([[7.0, 7.0, 17.0, 17.0]]), "labels": torch.tensor([2])}]
    loss = yolo_loss({8: (p8, c8), 16: (p16, c16)}, target, ANCHORS, 3)
    assert set(loss) == {"loss_box", "loss_obj", "loss_cls"}
    assert all(torch.isfinite(v) for v in loss.values())
    assert loss["loss_box"].item() < 1e-5
    assert loss["loss_obj"].item() > 0 and loss["loss_cls"].item() > 0


def test_select_detections_threshold_per_class_nms_and_cap():
    boxes = torch.tensor([[0.0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [50, 50, 60, 60]])
    obj = torch.tensor([5.0, 4.0, 3.0, -9.0])               # the last is below threshold
    cls = torch.tensor([[5.0, -5], [5, -5], [-5, 5], [5, -5]])
    det = select_detections(boxes, obj, cls, score_threshold=0.1, nms_iou=0.5, max_detections=10)
    # boxes 0 and 1 overlap in class 0: one survives; box 2 is class 1 and survives NMS
    assert det["labels"].tolist() == [0, 1]
    assert det["labels"].dtype == torch.int64
    assert torch.all(det["scores"][:-1] >= det["scores"][1:])
    assert len(select_detections(boxes, obj, cls, 0.1, 0.5, max_detections=1)["scores"]) == 1
    multi = select_detections(boxes[:1], obj[:1], torch.tensor([[5.0, 4.0]]), 0.1, 0.5, 10,
                              multi_label=True)
    assert sorted(multi["labels"].tolist()) == [0, 1]


def test_centre_term_zero_at_the_right_offset_and_pulls_towards_it():
    from loop_yolov3.loss import offset_kl

    frac = torch.tensor([0.04, 0.5, 0.9])
    exact = torch.log(frac / (1 - frac))
    assert torch.allclose(offset_kl(exact, frac), torch.zeros(3), atol=1e-5)
    logits = torch.zeros(3, requires_grad=True)  # every offset at the cell centre
    kl = offset_kl(logits, frac)
    assert kl[0] > 0 and kl[2] > 0 and kl[1].abs() < 1e-6
    kl.sum().backward()
    # the gradient in logit space is sigmoid(t) - frac, however large the box
    torch.testing.assert_close(logits.grad, 0.5 - frac)


def test_centre_term_only_with_its_weight_and_it_sees_a_centre_off_the_cell_centre():
    p8, p16 = torch.zeros(1, 2, 4, 4, 5), torch.zeros(1, 2, 2, 2, 5)
    c8, c16 = torch.zeros(1, 1, 4, 4, 3), torch.zeros(1, 1, 2, 2, 3)
    preds = {8: (p8, c8), 16: (p16, c16)}
    centred = [{"boxes": torch.tensor([[7.0, 7.0, 17.0, 17.0]]), "labels": torch.tensor([2])}]
    # the same box 3 px to the left: centre (9, 12), 1/8 into cell gx=1 in x, the middle in y
    shifted = [{"boxes": torch.tensor([[4.0, 7.0, 14.0, 17.0]]), "labels": torch.tensor([2])}]
    assert "loss_xy" not in yolo_loss(preds, centred, ANCHORS, 3)
    on = {"xy": 1.0}
    assert yolo_loss(preds, centred, ANCHORS, 3, weights=on)["loss_xy"].item() < 1e-5
    off = yolo_loss(preds, shifted, ANCHORS, 3, weights=on)["loss_xy"].item()
    assert off > 0.1
    assert yolo_loss(preds, shifted, ANCHORS, 3, weights={"xy": 2.0})["loss_xy"].item() == \
        pytest.approx(2 * off)
