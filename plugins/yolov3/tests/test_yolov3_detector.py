"""The yolov3 plugin through the registry: build, train a few steps, predict, freeze, load weights."""

import numpy as np
import pytest
import torch

from loop_yolov3.model import GroupedLogits
from loop_core.kit.backbone_weights import BackboneWeightsError
from loop_core.kit.plugin_tests import DetectorPluginTests, entry_fixture, one_thread  # noqa: F401
from loop_core.kit.testing import rectangles as _rectangles

TINY = {"variant": "tiny", "width_multiple": 0.25, "strides": [8, 16], "input_size": 64,
        "class_head": "shared"}


entry = entry_fixture("loop_yolov3.plugin", "yolov3")


def rectangles(n, h=48, w=64, num_classes=3, seed=0):
    """``n`` grey images with 1-2 coloured rectangles; the colour is the class."""
    return _rectangles(n, h, w, num_classes, seed, size=(10, 24))


def prepared(entry, num_classes=3, **over):
    model = entry.factory(num_classes, {**entry.config, **TINY, **over})
    _, targets = rectangles(8, num_classes=num_classes, seed=1)
    boxes = torch.cat([t["boxes"] for t in targets]).numpy()
    model.prepare(boxes[:, 2:] - boxes[:, :2], (48, 64))
    return model


class TestDetectorContract(DetectorPluginTests):
    """The tests every detector plugin passes (``loop_core.kit.plugin_tests``)."""

    name, module, distribution = "yolov3", "loop_yolov3.plugin", "loop-yolov3"
    loss_keys = frozenset({"loss_box", "loss_obj", "loss_cls"})
    train_steps, train_images, optimizer, lr, loss_drop = 20, 4, "adam", 3e-3, 0.5
    eval_sizes = ((48, 64), (100, 40))

    def build(self, entry, num_classes=3, **options):
        return prepared(entry, num_classes, **options)

    def samples(self, n, num_classes=3, seed=0):
        return rectangles(n, num_classes=num_classes, seed=seed)


def test_anchors_are_fitted_unless_given(entry):
    assert entry.config["anchors"] is None  # k-means on the training boxes (prepare)


def test_unknown_option_is_an_error(entry):
    with pytest.raises(ValueError, match="unknown detector option.*'widht'"):
        entry.factory(3, {**entry.config, "widht": 2})


def test_full_darknet53_builds_with_its_three_scales(entry):
    model = entry.factory(4, {**entry.config, "input_size": 64})
    n_units = sum(1 for m in model.backbone.modules() if type(m).__name__ == "Residual")
    assert n_units == 1 + 2 + 8 + 8 + 4
    assert model.strides == (8, 16, 32) and model.anchors.shape == (9, 2)
    with pytest.raises(RuntimeError, match="prepare"):
        model.eval()([torch.rand(3, 64, 64)])


def test_boxes_come_back_in_input_pixels(entry):
    """A prediction placed by hand at network pixels maps back through the letterbox scale."""
    model = prepared(entry, score_threshold=0.5).eval()
    image = torch.rand(3, 96, 128)  # scale 64 / 128 = 0.5 into the network
    preds, scales = model.raw([image])
    assert scales.tolist() == [0.5]
    from loop_yolov3.loss import decode_boxes

    p8, c8 = preds[8]
    with torch.no_grad():
        p8.zero_()
        p8[..., 4] = -20.0
        p8[0, 0, 2, 3, 4] = 20.0  # one confident box: cell (gy=2, gx=3) of stride 8
        c8[0, 0, 2, 3, 1] = 20.0
        for p, c in (preds[16],):
            p[..., 4] = -20.0
    expected = decode_boxes(p8, 8, model.anchors[:3])[0, 0, 2, 3] / 0.5
    from loop_yolov3.postprocess import flatten_predictions, select_detections

    boxes, obj, cls = flatten_predictions(preds, model.anchors)
    det = select_detections(boxes[0], obj[0], cls[0], 0.5, 0.45, 10)
    assert det["labels"].tolist() == [1]
    torch.testing.assert_close(det["boxes"][0] / 0.5, expected)


def test_prepare_scales_boxes_like_the_letterbox(entry):
    model = entry.factory(3, {**entry.config, **TINY, "input_size": 320})
    wh = np.repeat([[64.0, 32.0], [128.0, 128.0]], 10, axis=0)
    anchors = model.prepare(wh, (480, 640))  # 640 -> 320: half size
    assert anchors.shape == (6, 2)
    assert {tuple(a) for a in np.round(anchors)} == {(32.0, 16.0), (64.0, 64.0)}
    state = model.state_dict()
    fresh = entry.factory(3, {**entry.config, **TINY, "input_size": 320})
    fresh.load_state_dict(state)  # anchors travel with the checkpoint
    assert bool(fresh.anchors_ready) and torch.equal(fresh.anchors, model.anchors)


def test_prepare_without_image_size_fits_at_the_first_batch(entry):
    cfg = {**entry.config, **TINY}
    wh = np.random.default_rng(0).uniform(8, 40, (50, 2))
    exact = entry.factory(3, cfg)
    expected = exact.prepare(wh, (48, 64))
    waiting = entry.factory(3, cfg)
    assert waiting.prepare(wh) is None and not bool(waiting.anchors_ready)
    images, targets = rectangles(2)  # 48 x 64 frames
    waiting.train()(images, targets)
    np.testing.assert_allclose(waiting.anchors.numpy(), expected, rtol=1e-6)


def test_backbone_weights_load_and_mismatch(entry, tmp_path):
    donor = entry.factory(3, {**entry.config, **TINY})
    path = tmp_path / "tiny.pth"
    torch.save({f"module.{k}": v for k, v in donor.backbone.state_dict().items()}, path)
    model = entry.factory(3, {**entry.config, **TINY, "backbone_weights": str(path)})
    for k, v in donor.backbone.state_dict().items():
        assert torch.equal(model.backbone.state_dict()[k], v), k
    assert model.backbone_is_pretrained and not donor.backbone_is_pretrained
    with pytest.raises(BackboneWeightsError, match="mis-shaped"):
        entry.factory(3, {**entry.config, **TINY, "width_multiple": 0.5,
                          "backbone_weights": str(path)})
    with pytest.raises(BackboneWeightsError, match="no such file"):
        entry.factory(3, {**entry.config, **TINY, "backbone_weights": str(tmp_path / "nope.pth")})


def test_mobilenet_v2_backbone_loads_torchvision_state_dict(entry, tmp_path):
    from torchvision.models import mobilenet_v2

    reference = mobilenet_v2(weights=None)
    torch.nn.init.normal_(reference.features[0][0].weight)
    path = tmp_path / "mobilenet_v2.pth"
    torch.save(reference.state_dict(), path)  # keys 'features.*' and 'classifier.*'
    cfg = {**entry.config, **TINY, "backbone": "mobilenet_v2", "backbone_weights": str(path)}
    model = entry.factory(3, cfg)
    assert torch.equal(model.backbone.features[0][0].weight, reference.features[0][0].weight)
    feats = model.backbone(torch.rand(1, 3, 64, 64))
    assert {s: f.shape[1] for s, f in feats.items()} == {8: 32, 16: 96, 32: 320}
    bad = {k: v for k, v in reference.state_dict().items() if not k.startswith("features.18")}
    torch.save(bad, path)
    with pytest.raises(BackboneWeightsError, match="missing.*18"):
        entry.factory(3, cfg)


def test_darknet_has_no_pretrained_weights(entry):
    with pytest.raises(ValueError, match="mobilenet_v2"):
        entry.factory(3, {**entry.config, **TINY, "pretrained": True})


def test_overfits_a_few_images_and_finds_the_rectangles(entry):
    """Train on 4 images until the detector recovers their boxes and classes (IoU > 0.5)."""
    from torchvision.ops import box_iou

    torch.manual_seed(0)
    model = prepared(entry, score_threshold=0.3)
    images, targets = rectangles(4, seed=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(100):
        opt.zero_grad()
        sum(model(images, targets).values()).backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(images)
    found = total = 0
    for det, t in zip(out, targets):
        total += len(t["labels"])
        if len(det["boxes"]):
            iou = box_iou(t["boxes"], det["boxes"])
            for j, lab in enumerate(t["labels"]):
                k = iou[j].argmax()
                found += int(iou[j, k] > 0.5 and det["labels"][k] == lab)
    assert found >= total - 1, (found, total)


def test_class_groups_add_shared_logits(entry):
    # 6 classes = 2 parts x 3 bins; the group logits are added to every member's logit
    groups = [[0, 0, 0, 1, 1, 1], [0, 1, 2, 0, 1, 2]]
    torch.manual_seed(0)
    model = prepared(entry, num_classes=6, class_groups=groups)
    head = model.head
    assert head.num_group_logits == 5 and head.group_index.tolist() == [[0, 0, 0, 1, 1, 1],
                                                                        [2, 3, 4, 2, 3, 4]]
    conv = head.predict["8"][-1]
    with torch.no_grad():  # own logits 0, part logits 10/20, bin logits 1/2/3
        conv.bias.zero_()
        conv.weight.zero_()
        conv.bias[-11:] = torch.tensor([0, 0, 0, 0, 0, 0, 10, 20, 1, 2, 3], dtype=torch.float32)
    image = torch.rand(3, 48, 64)
    preds, _ = model.eval().raw([image])
    cls = preds[8][1]
    assert cls.shape[-1] == 6
    torch.testing.assert_close(cls[0, 0, 0, 0], torch.tensor([11., 12., 13., 21., 22., 23.]))
    # training keeps the parts and reads the cells the loss asks for: the same logits
    with torch.no_grad():
        conv.weight.normal_()
        parts = model.train().raw([image])[0][8][1]
    full = parts.full()
    assert isinstance(parts, GroupedLogits) and parts.shape == full.shape == cls.shape
    b, a, gy, gx = (torch.tensor(v) for v in ([0, 0, 0], [0, 0, 0], [0, 3, 5], [1, 7, 2]))
    assert torch.equal(parts.at(b, a, gy, gx), full[b, a, gy, gx])
    own = parts.own[0, 0, :, 3, 7]
    torch.testing.assert_close(full[0, 0, 3, 7], own + parts.groups[0, 0, [0, 0, 0, 1, 1, 1], 3, 7]
                               + parts.groups[0, 0, [2, 3, 4, 2, 3, 4], 3, 7])
    images, targets = rectangles(4, num_classes=6)
    losses = model.train()(images, [{**t, "labels": t["labels"]} for t in targets])
    sum(losses.values()).backward()
    assert conv.weight.grad[-5:].abs().sum() > 0  # the group logits learn
    with pytest.raises(ValueError, match="class_groups\\[1\\] must list 6"):
        entry.factory(6, {**entry.config, **TINY, "class_groups": [groups[0], [0, 1]]})


def test_the_core_fills_in_loop_class_groups(entry):
    from loop_core.codec import AngleCodec
    from loop_core.model_io import resolve_class_groups

    codec = AngleCodec(2, step_deg=90, symmetry=[1, 2])  # 4 + 2 expanded classes
    cfg = resolve_class_groups({**entry.config, **TINY, "class_groups": "loop"}, codec)
    assert cfg["class_groups"] == [[0, 0, 0, 0, 1, 1], [0, 1, 2, 3, 0, 1]]
    model = entry.factory(codec.num_expanded, cfg)
    assert model.head.num_group_logits == 2 + 4
    assert resolve_class_groups({"class_groups": None}, codec) == {"class_groups": None}
    with pytest.raises(ValueError, match="unresolved.*resolve_class_groups"):
        entry.factory(codec.num_expanded, {**entry.config, **TINY, "class_groups": "loop"})


@pytest.mark.parametrize("groups", [None, "loop"])
def test_onnx_export_matches_pytorch(entry, tmp_path, groups):
    """The graph gives PyTorch's detections (as a set: an untrained model's near-equal scores
    may come out in another order), with and without LOOP's class groups."""
    ort = pytest.importorskip("onnxruntime")
    from loop_core.codec import AngleCodec
    from loop_core.data.model import ClassInfo
    from loop_core.export import export_onnx, postprocess
    from loop_core.model_io import make_meta, resolve_class_groups
    from loop_core.wrapper import LoopWrapper

    classes = [ClassInfo("a", ratio=2.0), ClassInfo("b", ratio=1.5)]
    codec = AngleCodec(2, step_deg=45)
    cfg = {**entry.config, **TINY, "class_groups": groups, "score_threshold": 0.0,
           "max_detections": 100000, "name": "yolov3", "kind": "detector"}
    torch.manual_seed(0)
    model = entry.factory(codec.num_expanded, resolve_class_groups(cfg, codec))
    model.prepare(np.array([[12.0, 20.0], [20.0, 10.0], [16.0, 16.0]] * 3) + np.arange(9)[:, None],
                  (48, 64))
    meta = make_meta(cfg, codec, classes, LoopWrapper(codec, [2.0, 1.5], {"score_threshold": 0.0}))
    assert meta["detector"]["class_groups"] == groups  # rebuilt from the codec when loaded
    path = export_onnx(model.eval(), meta, tmp_path / "m.onnx", height=48, width=64)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    def rows(boxes, labels, scores):
        table = np.column_stack([np.asarray(labels, np.float64), np.round(np.asarray(boxes), 2),
                                 np.asarray(scores, np.float64)])
        return table[np.lexsort(table[:, :5].T[::-1])]

    # the traced size, its quarter turn, twice it and another aspect: the letterbox is traced
    # with the input's shape, so the graph is PyTorch's at every size (a graph of constant
    # sizes halved a doubled frame's boxes)
    for h, w in ((48, 64), (64, 48), (96, 128), (40, 70)):
        image = torch.rand(3, h, w)
        with torch.no_grad():
            ref = model([image])[0]
            # the traced letterbox is the eager one
            for mine, eager in zip(model._traced_letterbox(image), model.letterbox([image])):
                torch.testing.assert_close(mine, eager)
        got = session.run(None, {"image": image.numpy()})
        a, b = rows(*got), rows(ref["boxes"], ref["labels"], ref["scores"])
        if (h, w) == (48, 64):
            assert len(a) == len(b) > 10
            np.testing.assert_allclose(a, b, atol=2e-2)
            continue
        # elsewhere the resize rounds a little differently, and among this untrained model's
        # ~1e-4 scores NMS keeps a few other boxes: PyTorch's are (nearly) all in the graph's
        assert len(b) > 10 and abs(len(a) - len(b)) <= 0.05 * len(b), (h, w, len(a), len(b))
        near = np.abs(a[:, None, :5] - b[None, :, :5]).max(-1).min(0) < 2e-2
        assert near.mean() >= 0.95, (h, w, near.mean())
    from loop_core.export import load_sidecar

    assert load_sidecar(path)["input_hw"] is None  # any size (the module's onnx_any_size)
    # (the oriented decode after it is loop_core.export.postprocess, the same NumPy code for
    # both; on this untrained model's tied scores its NMS order is arbitrary)
    assert len(postprocess(*got, meta)["obb"]) > 0


def test_the_full_yolov3_warns_on_a_cpu_and_the_tiny_one_does_not(entry):
    full = entry.factory(3, {**entry.config, "variant": "full", "width_multiple": 1.0,
                             "input_size": 64})
    note = full.training_note("cpu")
    assert "GPU detector" in note and "detector=yolov3_tiny" in note
    assert full.training_note("cuda") is None
    assert entry.factory(3, {**entry.config, **TINY}).training_note("cpu") is None
