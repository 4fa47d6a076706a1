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


def test_fitted_anchor_sizes_are_the_parts_quantiles():
    """Shared sizes (MobileNetV3 FPN): evenly spaced quantiles from the 2nd to the 98th
    percentile on every map; one size a map (ResNet50 FPN): the quantiles dealt out in order."""
    import numpy as np
    from loop_fasterrcnn.detector import fit_anchor_sizes

    sizes = np.linspace(20.0, 120.0, 501)
    shared = fit_anchor_sizes(sizes, levels=3, per_level=5, shared=True)
    expect = np.round(np.percentile(sizes, [2, 26, 50, 74, 98]), 1)
    assert shared == [expect.tolist()] * 3
    single = fit_anchor_sizes(sizes, levels=5, per_level=1, shared=False)
    assert [row[0] for row in single] == expect.tolist()
    with pytest.raises(ValueError, match="anchor_sizes=null"):
        fit_anchor_sizes(np.zeros(2), levels=3, per_level=5, shared=True)


def test_anchor_sizes_auto_are_fitted_once_used_and_saved(entry):
    """``prepare`` without an image size waits for the first training batch; the sizes, in the
    network's pixels (torchvision's resize), go into the RPN's generator and through a state
    dict into a fresh model."""
    import numpy as np

    torch.manual_seed(0)
    model = mobile(entry, anchor_sizes="auto", min_size=48, max_size=64).train()
    assert model.anchor_sizes.tolist() == [[32.0, 64.0, 128.0, 256.0, 512.0]] * 3
    wh = np.array([[20.0, 10.0], [40.0, 30.0], [60.0, 50.0]] * 10)
    assert model.prepare(wh) is None
    model(*rectangles(2))  # 96x128 images, scaled by 0.5 to the 48 px short side
    expect = np.round(np.percentile(np.sqrt(wh.prod(1)) * 0.5, [2, 26, 50, 74, 98]), 1)
    assert model.anchor_sizes.tolist() == [expect.tolist()] * 3
    assert model.model.rpn.anchor_generator.sizes == (tuple(expect.tolist()),) * 3
    assert model.prepare(wh * 2, (96, 128)) == [expect.tolist()] * 3  # fitted once
    fresh = mobile(entry, anchor_sizes="auto", min_size=48, max_size=64)
    fresh.load_state_dict(model.state_dict())
    assert fresh.model.rpn.anchor_generator.sizes == (tuple(expect.tolist()),) * 3


def test_anchor_sizes_given_or_refused(entry):
    rows = [[8.0, 16.0, 24.0, 32.0, 48.0]] * 3
    assert mobile(entry, anchor_sizes=rows).model.rpn.anchor_generator.sizes == (
        (8.0, 16.0, 24.0, 32.0, 48.0),) * 3
    with pytest.raises(ValueError, match="3 rows of 5 positive sizes"):
        mobile(entry, anchor_sizes=[[8.0, 16.0]])
    model = mobile(entry, rpn_post_nms_top_n_train=100, rpn_pre_nms_top_n_test=50)
    assert model.model.rpn._post_nms_top_n["training"] == 100
    assert model.model.rpn._pre_nms_top_n["testing"] == 50


def test_a_gpu_variant_warns_on_a_cpu_and_the_cpu_preset_does_not(entry):
    """``training_note``: the ResNet50 FPN and the MobileNetV3 FPN above 320 px with
    torchvision's box head name the CPU preset on a CPU; the 320 px model and the preset's light
    head at 480 px have nothing to say, nor does any model on a GPU."""
    note = entry.factory(3, {**entry.config}).training_note("cpu")
    assert "GPU detector" in note and "detector=fasterrcnn_mobilenet" in note
    big = mobile(entry, variant="fasterrcnn_mobilenet_v3_large_fpn", min_size=480, max_size=640)
    assert "min_size=480" in big.training_note("cpu") and big.training_note("cuda") is None
    assert mobile(entry, min_size=320, max_size=427).training_note("cpu") is None
    light = mobile(entry, variant="fasterrcnn_mobilenet_v3_large_fpn", min_size=480,
                   max_size=640, representation_size=256)
    assert light.training_note("cpu") is None  # the preset's head at 480 px: 2.5-2.7 images/s


def test_class_groups_add_a_logit_per_group(entry):
    """6 classes = 2 parts x 3 bins: class ``k``'s score logit is its own plus its part's plus
    its bin's; the background's and the box deltas are the predictor's own; the groups learn."""
    groups = [[0, 0, 0, 1, 1, 1], [0, 1, 2, 0, 1, 2]]
    torch.manual_seed(0)
    model = mobile(entry, num_classes=6, class_groups=groups, representation_size=32).eval()
    predictor = model.model.roi_heads.box_predictor
    assert predictor.index.tolist() == [[0, 0, 0, 1, 1, 1], [2, 3, 4, 2, 3, 4]]
    assert predictor.cls_score.out_features == 7
    x = torch.rand(5, 32)
    with torch.no_grad():
        (own, own_deltas), g, (full, deltas) = predictor.own(x), predictor.groups(x), predictor(x)
    assert full.shape == (5, 7) and deltas.shape == (5, 28) and g.shape == (5, 5)
    torch.testing.assert_close(full[:, 0], own[:, 0])
    torch.testing.assert_close(full[:, 1:], own[:, 1:] + g[:, [0, 0, 0, 1, 1, 1]]
                               + g[:, [2, 3, 4, 2, 3, 4]])
    torch.testing.assert_close(deltas, own_deltas)
    images, targets = rectangles(2, num_classes=6)
    losses = model.train()(images, targets)
    sum(losses.values()).backward()
    assert predictor.groups.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="unresolved"):
        mobile(entry, num_classes=6, class_groups="loop")


def test_a_checkpoint_from_before_the_anchor_sizes_loads_with_torchvisions(entry):
    """A state dict without ``anchor_sizes`` (saved before they were state) loads strictly and
    keeps torchvision's sizes, which it was trained with."""
    torch.manual_seed(0)
    old = {k: v for k, v in mobile(entry).state_dict().items()
           if not k.startswith("anchor_sizes")}
    model = mobile(entry)
    default = model.anchor_sizes.clone()
    model.load_state_dict(old)
    assert torch.equal(model.anchor_sizes, default) and not bool(model.anchor_sizes_fitted)
