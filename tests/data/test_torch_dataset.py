"""The torch view: tensors, dtypes, RGB order, visibility filter, scenes, transforms, collate."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from loop_core.data import ClassInfo, Dataset, Frame, Scene
from loop_core.data.errors import FormatError
from loop_core.data.torch_dataset import OBBDataset, collate, load_image

torch.set_num_threads(1)
TOY = {"size": (40, 30)}  # the conftest's toy dataset at 40x30 px


def test_items_have_the_documented_types(toy):
    view = OBBDataset(toy)
    assert len(view) == 6 and view.num_classes == 3 and view.class_names == toy.class_names
    image, target = view[4]
    assert image.dtype == torch.float32 and image.shape == (3, 30, 40)
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    assert target["obb"].dtype == np.float64 and target["obb"].shape[1] == 5
    assert target["cls"].dtype == np.int64 and target["cls"].shape == (len(target["obb"]),)
    assert target["image_id"] == 4 and target["scene"] == "toy_01"
    assert target["path"] == str(toy.image_path(toy.scenes[1].frames[1]))
    assert view[-1][1]["image_id"] == 5
    with pytest.raises(IndexError):
        view[6]


def test_image_is_rgb_in_unit_range(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10, 128, 255  # B, G, R
    cv2.imwrite(str(tmp_path / "a.png"), img)
    t = load_image(tmp_path / "a.png")
    assert t.shape == (3, 4, 5)
    assert torch.allclose(t[:, 0, 0], torch.tensor([255, 128, 10]) / 255.0)


def test_visibility_threshold_filters_instances(toy):
    frame = toy.scenes[0].frames[0]
    assert (frame.visibility < 0.5).sum() == 1  # the toy marks one box in three as 0.3 visible
    kept = OBBDataset(toy, visibility_threshold=0.5).target(0)
    every = OBBDataset(toy, visibility_threshold=0.0).target(0)
    assert len(kept["cls"]) == len(frame) - 1 and len(every["cls"]) == len(frame)
    assert np.array_equal(kept["obb"], frame.obb[frame.visibility >= 0.5])
    assert (kept["visibility"] >= 0.5).all()
    with pytest.raises(ValueError, match="visibility_threshold"):
        OBBDataset(toy, visibility_threshold=1.5)


def test_targets_are_copies(toy):
    view = OBBDataset(toy)
    view.target(0)["obb"][:] = 0
    assert (toy.scenes[0].frames[0].obb != 0).any()


def test_scene_selection_keeps_the_given_order(toy):
    view = OBBDataset(toy, scenes=["toy_01", "toy_00"])
    assert [view.target(i)["scene"] for i in range(len(view))] == ["toy_01"] * 3 + ["toy_00"] * 3
    with pytest.raises(KeyError, match="no scene 'nope'"):
        OBBDataset(toy, scenes=["nope"])


def test_transform_sees_image_and_target(toy):
    def flip(image, target):
        target = dict(target)
        obb = target["obb"].copy()
        obb[:, 0] = image.shape[2] - obb[:, 0]
        target["obb"] = obb
        return image.flip(-1), target

    plain, flipped = OBBDataset(toy), OBBDataset(toy, transform=flip)
    (a, ta), (b, tb) = plain[0], flipped[0]
    assert torch.equal(a.flip(-1), b)
    assert np.allclose(tb["obb"][:, 0], 40 - ta["obb"][:, 0])


def test_collate_with_a_dataloader(toy):
    loader = DataLoader(OBBDataset(toy), batch_size=4, shuffle=False, collate_fn=collate)
    batches = list(loader)
    assert [len(images) for images, _ in batches] == [4, 2]
    images, targets = batches[0]
    assert isinstance(images, list) and isinstance(targets, list)
    assert [t["image_id"] for t in targets] == [0, 1, 2, 3]
    assert all(img.shape == (3, 30, 40) for img in images)


def test_missing_or_resized_image_is_an_error(toy):
    view = OBBDataset(toy)
    path = toy.image_path(toy.scenes[0].frames[1])
    cv2.imwrite(str(path), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(FormatError, match="labels say 40x30"):
        view[1]
    path.unlink()
    with pytest.raises(FormatError, match="missing or cannot be decoded") as err:
        view[1]
    assert err.value.path == path


def test_empty_frames_give_empty_targets(tmp_path):
    cv2.imwrite(str(tmp_path / "e.png"), np.zeros((8, 8, 3), np.uint8))
    ds = Dataset([ClassInfo("a", 1.0)], [Scene("s", [Frame("e.png", 8, 8)])], tmp_path)
    image, target = OBBDataset(ds)[0]
    assert target["obb"].shape == (0, 5) and target["cls"].shape == (0,)
    assert image.shape == (3, 8, 8)
