"""loop_core.kit, the plugin author's kit: the testing helpers catch what they are meant to catch,
round-trip a format and write a toy dataset in either layout; the formats kit is the formats'
own code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from loop_core.kit.testing import check_backbone_freezes, check_detections, rectangles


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


def test_torch_threads_restores_the_count_even_after_an_error():
    from loop_core.kit.testing import torch_threads

    before = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with torch_threads(1):
            assert torch.get_num_threads() == 1
            raise RuntimeError("inside")
    assert torch.get_num_threads() == before


def test_registry_entry_registers_only_the_given_plugin_module():
    import loop_yolov3.plugin

    from loop_core.kit.testing import installed_entry, registry_entry

    entry = registry_entry(loop_yolov3.plugin, "yolov3")
    assert entry.kind == "detector" and entry.module == "loop_yolov3.plugin"
    with pytest.raises(Exception, match="ssd"):
        registry_entry(loop_yolov3.plugin, "ssd")  # the other plugins were not loaded
    assert installed_entry("ssd").distribution == "loop-ssd"


def test_kit_round_trips_a_core_format(tmp_path):
    from loop_core.data.formats import CORE_FORMATS
    from loop_core.kit.testing import check_format_round_trip, make_toy_dataset

    toy = make_toy_dataset(tmp_path / "src", scenes=1, frames=2, size=(64, 48), instances=2)
    check_format_round_trip(CORE_FORMATS["native"], toy, tmp_path / "native")


def test_the_kit_is_the_formats_own_code():
    from loop_core.data.formats import _common
    from loop_core.kit import formats

    assert formats.WritePlan is _common.WritePlan and formats.Format is _common.Format


def test_make_toy_dataset_writes_what_it_returns_in_either_layout(tmp_path):
    from loop_core.data.formats import native
    from loop_core.kit.testing import make_toy_dataset, toy_classes

    for layout, size, ext in (("random", (64, 48), "png"), ("pair", (128, 96), "jpg")):
        toy = make_toy_dataset(tmp_path / layout, scenes=3, frames=2, layout=layout,
                               train_scenes=2)
        back = native.read_dataset(tmp_path / layout)
        assert back.classes == toy.classes == toy_classes(layout)
        assert back.split() == {"train": ["toy_00", "toy_01"], "simple": ["toy_02"]}
        for (_, a), (_, b) in zip(toy.frames(), back.frames()):
            assert (b.width, b.height) == size and b.image.endswith(f".{ext}")
            assert np.array_equal(a.obb, b.obb) and np.array_equal(a.cls, b.cls)
        again = make_toy_dataset(tmp_path / f"{layout}_again", scenes=3, frames=2, layout=layout)
        assert all(np.array_equal(a.obb, b.obb) for (_, a), (_, b) in zip(toy.frames(),
                                                                          again.frames()))
    with pytest.raises(ValueError, match="layout"):
        make_toy_dataset(tmp_path / "other", layout="grid")


def test_class_groups_index_and_add_the_group_logits():
    """Two groupings of 4 classes (part, bin): their columns follow each other, and each class's
    logit gets its part's and its bin's added."""
    from loop_core.kit.class_groups import add_group_logits, group_index

    index = group_index([[0, 0, 1, 1], [0, 1, 0, 1]], 4)
    assert index.tolist() == [[0, 0, 1, 1], [2, 3, 2, 3]]
    assert group_index(None, 4).shape == (0, 4)
    own = torch.zeros(2, 4)
    groups = torch.tensor([[1.0, 2.0, 10.0, 20.0], [0.0, 0.0, 0.0, 0.0]])
    assert add_group_logits(own, groups, index).tolist() == [[11.0, 21.0, 12.0, 22.0],
                                                             [0.0, 0.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="must list 4"):
        group_index([[0, 1]], 4)
