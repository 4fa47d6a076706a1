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


def test_fitted_default_boxes_span_the_parts_sizes():
    """The scales run from the 20th percentile of the parts' relative sizes to the 95th at the
    third map, on at the same ratio (capped at 1), plus torchvision's extra 1."""
    import numpy as np
    from loop_ssd.detector import fit_box_scales

    sizes = np.linspace(0.05, 0.35, 1001)
    scales = fit_box_scales(sizes, levels=6)
    low, high = np.percentile(sizes, [20, 95])
    assert len(scales) == 7 and scales[-1] == 1.0
    assert scales[0] == pytest.approx(low) and scales[2] == pytest.approx(high)
    assert scales[1] == pytest.approx(np.sqrt(low * high))
    assert all(b >= a for a, b in zip(scales, scales[1:])) and max(scales) <= 1.0
    with pytest.raises(ValueError, match="box_scales=null"):
        fit_box_scales(np.zeros(3), levels=6)


def test_box_scales_auto_are_fitted_once_used_and_saved(entry):
    """``prepare`` without an image size waits for the first training batch; the fit puts the
    scales into torchvision's generator (its smallest default box is the first scale times the
    input), and a state dict carries them into a fresh model, which predicts the same."""
    import numpy as np

    torch.manual_seed(0)
    model = lite(entry, box_scales="auto").train()
    before = [float(v) for v in model.box_scales]
    assert before == pytest.approx([0.2, 0.35, 0.5, 0.65, 0.8, 0.95, 1.0])  # torchvision's
    wh = np.array([[12.0, 10.0], [20.0, 16.0], [30.0, 25.0]] * 10)
    assert model.prepare(wh) is None  # waits for the image size
    model(*rectangles(2))             # 96x128 images
    fitted = [float(v) for v in model.box_scales]
    rel = np.sqrt(wh.prod(1) / (96 * 128))
    assert fitted[0] == pytest.approx(np.percentile(rel, 20))
    assert model.model.anchor_generator.scales == pytest.approx(fitted)
    assert bool(model.box_scales_fitted)
    assert model.prepare(wh * 3, (96, 128)) == pytest.approx(fitted)  # kept: fitted once
    fresh = lite(entry, box_scales="auto")
    fresh.load_state_dict(model.state_dict())
    assert fresh.model.anchor_generator.scales == pytest.approx(fitted)
    model.eval(), fresh.eval()
    image = [rectangles(1)[0][0]]
    with torch.no_grad():
        a, b = model(image)[0], fresh(image)[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["scores"], b["scores"])


def test_box_scales_null_keep_torchvisions_and_a_bad_list_is_refused(entry):
    model = lite(entry)
    assert model.prepare([[10.0, 10.0]], (96, 128)) == pytest.approx(
        [0.2, 0.35, 0.5, 0.65, 0.8, 0.95, 1.0])
    given = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0]
    assert lite(entry, box_scales=given).model.anchor_generator.scales == pytest.approx(given)
    with pytest.raises(ValueError, match="7 increasing scales"):
        lite(entry, box_scales=[0.3, 0.2])


def test_class_groups_add_a_logit_per_group(entry):
    """6 classes = 2 parts x 3 bins: class ``k``'s logit is its own plus its part's plus its
    bin's; the background's is its own; the group logits learn."""
    groups = [[0, 0, 0, 1, 1, 1], [0, 1, 2, 0, 1, 2]]
    torch.manual_seed(0)
    model = lite(entry, num_classes=6, class_groups=groups).eval()
    head = model.model.head.classification_head
    assert head.index.tolist() == [[0, 0, 0, 1, 1, 1], [2, 3, 4, 2, 3, 4]]
    image = [torch.rand(3, 96, 128)]
    with torch.no_grad():
        x = model.model.transform(image)[0].tensors
        features = list(model.model.backbone(x).values())
        own, g, full = head.own(features), head.groups(features), head(features)
    assert own.shape == full.shape and full.shape[-1] == 7 and g.shape[-1] == 5
    torch.testing.assert_close(full[..., 0], own[..., 0])
    torch.testing.assert_close(full[..., 1:], own[..., 1:] + g[..., [0, 0, 0, 1, 1, 1]]
                               + g[..., [2, 3, 4, 2, 3, 4]])
    images, targets = rectangles(4, num_classes=6)
    losses = model.train()(images, targets)
    sum(losses.values()).backward()
    assert sum(p.grad.abs().sum() for p in head.groups.parameters() if p.grad is not None) > 0
    with pytest.raises(ValueError, match="class_groups\\[1\\] must list 6"):
        lite(entry, num_classes=6, class_groups=[groups[0], [0, 1]])
    with pytest.raises(ValueError, match="unresolved"):
        lite(entry, num_classes=6, class_groups="loop")


def test_the_ssdlite_preset_builds_with_the_cores_groupings():
    """``detector=ssdlite`` through the core: the default boxes fitted, LOOP's groupings in."""
    from loop_core.codec import AngleCodec
    from loop_core.model_io import build_detector

    codec = AngleCodec(2, step_deg=90, symmetry=[1, 2])  # 4 + 2 expanded classes
    model = build_detector({"name": "ssd", "variant": LITE, "input_size": 128,
                            "box_scales": "auto", "class_groups": "loop"}, codec)
    head = model.model.head.classification_head
    assert head.index.tolist() == [[0, 0, 0, 0, 1, 1], [2, 3, 4, 5, 2, 3]]
    assert model.fits_generator


def test_ssd300_warns_on_a_cpu_and_ssdlite_does_not(entry):
    ssd300 = entry.factory(3, entry.config)
    note = ssd300.training_note("cpu")
    assert "GPU detector" in note and "detector=ssdlite" in note
    assert ssd300.training_note("cuda") is None
    assert lite(entry).training_note("cpu") is None


def test_a_checkpoint_from_before_the_box_scales_loads_with_torchvisions(entry):
    """A state dict without ``box_scales`` (saved before they were state) loads strictly and
    keeps torchvision's scales, which it was trained with."""
    torch.manual_seed(0)
    old = {k: v for k, v in lite(entry).state_dict().items() if not k.startswith("box_scales")}
    model = lite(entry)
    default = model.box_scales.clone()
    model.load_state_dict(old)
    assert torch.equal(model.box_scales, default) and not bool(model.box_scales_fitted)
