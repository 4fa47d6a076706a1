"""The ssd plugin through the registry: both torchvision models, training, contract, weights."""

import pytest
import torch

from loop_core.kit.backbone_weights import BackboneWeightsError
from loop_core.kit.plugin_tests import (TorchvisionDetectorTests, entry_fixture,  # noqa: F401
                                        one_thread)
from loop_core.kit.testing import rectangles as _rectangles

LITE = "ssdlite320_mobilenet_v3_large"


entry = entry_fixture("loop_ssd.plugin", "ssd")


def rectangles(n, h=96, w=128, num_classes=3, seed=0):
    """``n`` grey images with 1-2 coloured rectangles; the colour is the class."""
    return _rectangles(n, h, w, num_classes, seed, size=(20, 48))


def lite(entry, num_classes=3, **over):
    return entry.factory(num_classes, {**entry.config, "variant": LITE, "input_size": 128, **over})


class TestDetectorContract(TorchvisionDetectorTests):
    """The tests every detector plugin passes (``loop_core.kit.plugin_tests``)."""

    name, module, distribution = "ssd", "loop_ssd.plugin", "loop-ssd"
    loss_keys = frozenset({"bbox_regression", "classification"})
    train_steps = 12

    def build(self, entry, num_classes=3, **options):
        return lite(entry, num_classes, **options)

    def samples(self, n, num_classes=3, seed=0):
        return rectangles(n, num_classes=num_classes, seed=seed)


def test_an_unknown_variant_is_refused(entry):
    with pytest.raises(ValueError, match="choose one of"):
        entry.factory(3, {**entry.config, "variant": "ssd512"})


def test_ssd300_vgg16_builds_and_predicts(entry):
    model = entry.factory(4, entry.config).eval()
    assert model.model.transform.fixed_size == (300, 300)
    assert model.model.head.classification_head.module_list[0].out_channels % 5 == 0  # 4 + bg
    with torch.no_grad():
        out = model([torch.rand(3, 60, 80)])
    assert out[0]["boxes"].shape[1] == 4
    with pytest.raises(ValueError, match="300 px"):
        entry.factory(4, {**entry.config, "input_size": 320})


def test_ssdlite_trains_on_a_batch_of_one(entry):
    """An epoch's last batch may hold one image (``loop compare detector=ssdlite`` ended in a
    traceback there): its loss and gradients are finite, the BatchNorm layers normalise it with
    their running statistics, which it leaves as they were, and every layer is back in training."""
    torch.manual_seed(0)
    model = lite(entry).train()
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    before = [m.running_mean.clone() for m in norms]
    images, targets = rectangles(1)
    losses = model(images, targets)
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert all(torch.equal(m.running_mean, b) for m, b in zip(norms, before))
    assert all(m.training for m in model.modules())
    model(*rectangles(2))  # a batch of two still updates the statistics
    assert not all(torch.equal(m.running_mean, b) for m, b in zip(norms, before))


def test_vgg16_backbone_weights_load_in_order(entry, tmp_path):
    from torchvision.models import vgg16

    features = vgg16(weights=None).features
    path = tmp_path / "vgg16.pth"
    torch.save({f"features.{k}": v for k, v in features.state_dict().items()}, path)
    model = entry.factory(3, {**entry.config, "backbone_weights": str(path)})
    assert torch.equal(model.model.backbone.features[0].weight, features[0].weight)
    assert torch.equal(model.model.backbone.extra[0][1].weight, features[24].weight)  # conv5_1
    assert model.backbone_is_pretrained


def test_ssdlite_backbone_weights_mismatch_is_explained(entry, tmp_path):
    from torchvision.models import mobilenet_v3_large

    path = tmp_path / "mnv3.pth"
    torch.save(mobilenet_v3_large(weights=None).state_dict(), path)
    with pytest.raises(BackboneWeightsError, match="reduced tail"):
        lite(entry, backbone_weights=str(path))
