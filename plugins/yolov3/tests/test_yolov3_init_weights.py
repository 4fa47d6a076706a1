"""``detector.init_weights``: the class-free tensors of a trained YOLOv3 model exported, loaded into
a model for other classes, refused when they do not fit; the shipped pretraining loads and trains."""

import numpy as np
import pytest
import torch

from loop_core.kit.plugin_tests import entry_fixture, one_thread  # noqa: F401
from loop_core.kit.testing import rectangles
from loop_yolov3.init_weights import (InitWeightsError, export, load, read, synthetic_path,
                                      transferable)

TINY = {"variant": "tiny", "width_multiple": 0.25, "strides": [8, 16], "input_size": 64,
        "class_head": "shared"}

entry = entry_fixture("loop_yolov3.plugin", "yolov3")


def checkpoint(tmp_path, model, options):
    """A ``loop train``-shaped checkpoint of ``model`` built with ``options``."""
    path = tmp_path / "best.ckpt"
    torch.save({"model": model.state_dict(), "meta": {"detector": {"name": "yolov3", **options}}},
               path)
    return path


def test_exported_tensors_load_into_a_model_of_other_classes(entry, tmp_path):
    options = {**entry.config, **TINY}
    source = entry.factory(5, options)
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    path = tmp_path / "init.pt"
    meta = export(checkpoint(tmp_path, source, options), path, {"samples": 7})
    assert meta["samples"] == 7 and meta["detector"]["width_multiple"] == 0.25
    target = entry.factory(2, {**options, "init_weights": str(path)})
    src, dst = source.state_dict(), target.state_dict()
    for key in src:
        if key.startswith("backbone.") or ".fuse." in key or ".lateral." in key:
            assert torch.allclose(src[key].float(), dst[key].float(), atol=2e-2 * src[key].float().abs().max() + 1e-3), key
    for s in ("8", "16"):
        w_src, w_dst = src[f"head.predict.{s}.1.weight"], dst[f"head.predict.{s}.1.weight"]
        rows = 3 * 5  # anchors x (box, objectness)
        assert torch.allclose(w_src[:rows], w_dst[:rows], atol=1e-2 * w_src.abs().max())
        assert w_dst.shape[0] != w_src.shape[0]  # the class rows: another class count
        assert not torch.allclose(w_dst[rows:rows + 2], w_src[rows:rows + 2])  # left fresh


def test_init_weights_that_do_not_fit_are_refused_with_the_fix(entry, tmp_path):
    options = {**entry.config, **TINY}
    path = tmp_path / "init.pt"
    export(checkpoint(tmp_path, entry.factory(3, options), options), path)
    with pytest.raises(InitWeightsError, match="does not fit.*width_multiple.*init_weights=null"):
        entry.factory(3, {**options, "width_multiple": 0.5, "init_weights": str(path)})
    with pytest.raises(InitWeightsError, match="no such file"):
        entry.factory(3, {**options, "init_weights": str(tmp_path / "gone.pt")})
    (tmp_path / "bad.pt").write_bytes(b"not a file of weights")
    with pytest.raises(InitWeightsError, match="not an init_weights file"):
        read(tmp_path / "bad.pt")


def test_transferable_leaves_out_the_class_rows():
    state = {"backbone.a.weight": torch.zeros(2), "head.fuse.8.0.weight": torch.zeros(2),
             "head.predict.8.0.conv.weight": torch.zeros(3),
             "head.predict.8.1.weight": torch.arange(40.0).view(20, 2, 1, 1),
             "head.predict.8.1.bias": torch.arange(20.0), "anchors": torch.zeros(6, 2)}
    out = transferable(state, box_rows=15)
    assert set(out) == {"backbone.a.weight", "head.fuse.8.0.weight",
                        "head.predict.8.0.conv.weight", "head.predict.8.box_obj.weight",
                        "head.predict.8.box_obj.bias"}
    assert out["head.predict.8.box_obj.bias"].tolist() == list(range(15))


@pytest.fixture
def shipped():
    path = synthetic_path("tiny")
    if not path.is_file():
        pytest.fail(f"{path} is missing: rebuild it with `make pretrained-weights`")
    return path


def test_the_shipped_pretraining_loads_and_trains(entry, shipped, one_thread):  # noqa: F811
    """The file the yolov3_tiny preset starts from: small, read without running code, every
    tensor fits the preset, and a model built on it trains (the loss falls)."""
    assert shipped.stat().st_size < 8e6
    obj = torch.load(shipped, map_location="cpu", weights_only=True)
    assert obj["meta"]["detector"]["variant"] == "tiny"
    preset = {**entry.config, "variant": "tiny", "width_multiple": 0.5, "strides": [8, 16],
              "class_head": "shared", "input_size": 64}
    fresh = entry.factory(3, preset)
    model = entry.factory(3, {**preset, "init_weights": "synthetic"})
    key = "backbone.s8.0.conv.weight" if "backbone.s8.0.conv.weight" in obj["state_dict"] else \
        next(k for k in obj["state_dict"] if k.startswith("backbone."))
    assert torch.equal(model.state_dict()[key], obj["state_dict"][key].float())
    assert not torch.equal(fresh.state_dict()[key], model.state_dict()[key])
    images, targets = rectangles(4, 48, 64, 3, seed=2, size=(10, 24))
    boxes = torch.cat([t["boxes"] for t in targets]).numpy()
    model.prepare(boxes[:, 2:] - boxes[:, :2], (48, 64))
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.isfinite(losses).all() and losses[-1] < 0.6 * losses[0]


def test_loop_train_says_in_one_line_when_init_weights_are_missing(tmp_path, capsys):
    from loop_core.cli import main
    from loop_core.kit.testing import make_toy_dataset

    make_toy_dataset(tmp_path / "toy", layout="pair")
    code = main(["train", f"dataset.root={tmp_path / 'toy'}", f"out={tmp_path / 'run'}",
                 "train=smoke", f"detector.init_weights={tmp_path / 'gone.pt'}", "progress=false"])
    err = capsys.readouterr().err
    assert code == 2 and "init_weights=" in err and "no such file" in err
    assert "Traceback" not in err
