"""The fasterrcnn plugin through the registry: both torchvision models, training, contract, weights."""

import numpy as np
import pytest
import torch

from loop_fasterrcnn.plugin import CONFIG
from loop_core.kit.backbone_weights import BackboneWeightsError
from loop_core.kit.testing import (check_backbone_freezes, check_detections, installed_entry,
                               registry_entry, torch_threads)
from loop_core.kit.testing import rectangles as _rectangles

MOBILE = "fasterrcnn_mobilenet_v3_large_320_fpn"


@pytest.fixture(autouse=True)
def _threads():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def entry():
    """The registry entry, through the hook, without importing the other installed plugins."""
    import loop_fasterrcnn.plugin

    return registry_entry(loop_fasterrcnn.plugin, "fasterrcnn")


def test_the_entry_point_registers_it():
    entry = installed_entry("fasterrcnn")
    assert entry.module == "loop_fasterrcnn.plugin" and entry.distribution == "loop-fasterrcnn"


def rectangles(n, h=96, w=128, num_classes=3, seed=0):
    """``n`` grey images with 1-2 coloured rectangles; the colour is the class."""
    return _rectangles(n, h, w, num_classes, seed, size=(20, 48))


def mobile(entry, num_classes=3, **over):
    cfg = {**entry.config, "variant": MOBILE, "min_size": 96, "max_size": 128,
           "box_batch_size_per_image": 64, **over}
    return entry.factory(num_classes, cfg)


def test_registered_with_every_option(entry):
    assert entry.kind == "detector" and set(CONFIG) <= set(entry.config)
    assert entry.config["pretrained"] is False and entry.config["backbone_weights"] is None
    with pytest.raises(ValueError, match="unknown detector option"):
        entry.factory(3, {**entry.config, "minsize": 3})
    with pytest.raises(ValueError, match="choose one of"):
        entry.factory(3, {**entry.config, "variant": "maskrcnn"})


def test_resnet50_fpn_builds_without_the_800px_upscale(entry):
    model = entry.factory(4, entry.config)
    assert model.model.transform.min_size == (480,) and model.model.transform.max_size == 640
    assert model.model.roi_heads.box_predictor.cls_score.out_features == 5  # + background
    images, _ = model.model.transform([torch.rand(3, 480, 640)])
    assert images.image_sizes == [(480, 640)]


def test_training_steps_lower_the_loss(entry):
    torch.manual_seed(0)
    model = mobile(entry).train()
    images, targets = rectangles(2)
    opt = torch.optim.SGD(model.parameters(), lr=0.02, momentum=0.9)
    totals = []
    for _ in range(10):
        losses = model(images, targets)
        assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_objectness",
                               "loss_rpn_box_reg"}
        total = sum(losses.values())
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        opt.step()
        totals.append(total.item())
    assert np.mean(totals[-3:]) < 0.7 * np.mean(totals[:3])


def test_eval_output_follows_the_contract(entry):
    torch.manual_seed(0)
    model = mobile(entry, num_classes=4, score_threshold=0.0, max_detections=9).eval()
    images = [torch.rand(3, 96, 128), torch.rand(3, 150, 70)]
    with torch.no_grad():
        out = model(images)
    check_detections(out, images, num_classes=4, max_detections=9, require_detections=False)


def test_labels_are_shifted_past_the_background(entry):
    model = mobile(entry, num_classes=2).train()
    seen = {}
    inner = model.model.forward

    def spy(images, targets=None):
        seen["labels"] = [t["labels"].tolist() for t in targets]
        return inner(images, targets)

    model.model.forward = spy
    images, targets = rectangles(2, num_classes=2, seed=4)
    model(images, targets)
    assert seen["labels"] == [[v + 1 for v in t["labels"].tolist()] for t in targets]
    with pytest.raises(ValueError, match="0..1"):
        model(images, [{"boxes": t["boxes"], "labels": t["labels"] + 2} for t in targets])


def test_frozen_backbone_does_not_move(entry):
    torch.manual_seed(0)
    check_backbone_freezes(mobile(entry).train(), *rectangles(2))


def test_backbone_weights_load_and_mismatch(entry, tmp_path):
    from torchvision.models import mobilenet_v3_large

    reference = mobilenet_v3_large(weights=None)
    path = tmp_path / "mnv3.pth"
    torch.save({f"module.{k}": v for k, v in reference.state_dict().items()}, path)
    model = mobile(entry, backbone_weights=str(path))
    body = model.feature_extractor.state_dict()
    for k, v in reference.features.state_dict().items():
        assert torch.equal(body[k], v), k
    assert model.backbone_is_pretrained and not mobile(entry).backbone_is_pretrained
    with pytest.raises(BackboneWeightsError, match="conv1.weight"):
        entry.factory(3, {**entry.config, "backbone_weights": str(path)})  # resnet50 body
