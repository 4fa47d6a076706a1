"""The fasterrcnn plugin through the registry: both torchvision models, training, contract, weights."""

import pytest
import torch

from loop_core.kit.backbone_weights import BackboneWeightsError
from loop_core.kit.plugin_tests import (TorchvisionDetectorTests, entry_fixture,  # noqa: F401
                                        one_thread)
from loop_core.kit.testing import rectangles as _rectangles

MOBILE = "fasterrcnn_mobilenet_v3_large_320_fpn"


entry = entry_fixture("loop_fasterrcnn.plugin", "fasterrcnn")


def rectangles(n, h=96, w=128, num_classes=3, seed=0):
    """``n`` grey images with 1-2 coloured rectangles; the colour is the class."""
    return _rectangles(n, h, w, num_classes, seed, size=(20, 48))


def mobile(entry, num_classes=3, **over):
    cfg = {**entry.config, "variant": MOBILE, "min_size": 96, "max_size": 128,
           "box_batch_size_per_image": 64, **over}
    return entry.factory(num_classes, cfg)


class TestDetectorContract(TorchvisionDetectorTests):
    """The tests every detector plugin passes (``loop_core.kit.plugin_tests``)."""

    name, module, distribution = "fasterrcnn", "loop_fasterrcnn.plugin", "loop-fasterrcnn"
    loss_keys = frozenset({"loss_classifier", "loss_box_reg", "loss_objectness",
                           "loss_rpn_box_reg"})
    detects_at_random = False  # an untrained two-stage model proposes nothing

    def build(self, entry, num_classes=3, **options):
        return mobile(entry, num_classes, **options)

    def samples(self, n, num_classes=3, seed=0):
        return rectangles(n, num_classes=num_classes, seed=seed)


def test_an_unknown_variant_is_refused(entry):
    with pytest.raises(ValueError, match="choose one of"):
        entry.factory(3, {**entry.config, "variant": "maskrcnn"})


def test_resnet50_fpn_builds_without_the_800px_upscale(entry):
    model = entry.factory(4, entry.config)
    assert model.model.transform.min_size == (480,) and model.model.transform.max_size == 640
    assert model.model.roi_heads.box_predictor.cls_score.out_features == 5  # + background
    images, _ = model.model.transform([torch.rand(3, 480, 640)])
    assert images.image_sizes == [(480, 640)]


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
