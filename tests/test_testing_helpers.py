"""The plugin-testing helpers catch what they are meant to catch."""

from __future__ import annotations

import pytest
import torch

from loop_core.testing import check_backbone_freezes, check_detections, rectangles


def _det(boxes, labels):
    boxes = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)
    return {"boxes": boxes, "labels": torch.tensor(labels, dtype=torch.int64),
            "scores": torch.ones(len(labels))}


def test_check_detections_accepts_a_good_output_and_rejects_bad_ones():
    image = torch.zeros(3, 40, 60)
    check_detections([_det([[1, 2, 30, 20]], [2])], [image], num_classes=3, max_detections=5)
    with pytest.raises(AssertionError):  # label out of range
        check_detections([_det([[1, 2, 30, 20]], [3])], [image], 3, 5)
    with pytest.raises(AssertionError):  # box outside the image
        check_detections([_det([[1, 2, 70, 20]], [0])], [image], 3, 5)
    with pytest.raises(AssertionError):  # no detection where some are required
        check_detections([_det([], [])], [image], 3, 5)
    check_detections([_det([], [])], [image], 3, 5, require_detections=False)


class _Toy(torch.nn.Module):
    def __init__(self, shared_backbone: bool):
        super().__init__()
        self.backbone = torch.nn.Linear(3, 3)
        self.head = self.backbone if shared_backbone else torch.nn.Linear(3, 1)

    def backbone_parameters(self):
        return self.backbone.parameters()

    def forward(self, images, targets):
        x = torch.stack([im.mean(dim=(1, 2)) for im in images])
        return {"loss": self.head(self.backbone(x)).pow(2).mean()}


def test_check_backbone_freezes():
    images, targets = rectangles(2, h=16, w=16, size=(4, 8))
    check_backbone_freezes(_Toy(shared_backbone=False), images, targets)
    with pytest.raises(AssertionError):  # the backbone is everything: nothing else can move
        check_backbone_freezes(_Toy(shared_backbone=True), images, targets)
