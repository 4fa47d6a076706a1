"""The pose stage through LOOP's paths: learnt by `loop train`, saved with the model, attached
by load_model, run by predict_oriented (and so by predict, eval, compare and servo), switched
off by `wrapper.pose.enabled=false`, added to an older checkpoint, and shipped with the ONNX
model for loop_core.export.postprocess."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG  # noqa: E402
from tests.fcos_tiny import register_fcos_tiny  # noqa: E402

from loop_core.model_io import load_model  # noqa: E402
from loop_core.train import predict_oriented, read_image, train_model  # noqa: E402

NAME = "fcos_tiny_pose"
TRAIN = {"epochs": 1, "freeze_backbone_epochs": 0, "batch_size": 2, "val_fraction": 0.5,
         "val_max_frames": 2}

TRAINING_TOY = {"frames": 8}


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_fcos_tiny(NAME)


def _train(toy, out, wrapper_cfg):
    logs = []
    train_model(toy.subset(["toy_00"]), {**CONFIG, "name": NAME}, {"angle_step": 30},
                {"score_threshold": 0.0, **wrapper_cfg}, TRAIN, out, progress=False,
                log=logs.append)
    return logs


@pytest.fixture(scope="module")
def trained(training_toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("model")
    logs = _train(training_toy, out, {"pose": {"min_score": 0.0}})
    return out / "last.ckpt", logs


def test_train_learns_templates_and_saves_them(trained):
    ckpt, logs = trained
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert state["pose"]["version"] == 1 and len(state["pose"]["templates"]) == 2
    assert all(t is not None for t in state["pose"]["templates"])
    assert any("pose stage: 2/2 part templates" in line for line in logs)


def test_load_model_attaches_the_stage_and_predict_runs_it(trained, training_toy):
    model, wrapper, _ = load_model(trained[0])
    assert wrapper.refines_poses
    image = read_image(training_toy.image_path(training_toy.scene("toy_01").frames[0]))
    pred = predict_oriented(model, wrapper, [image])[0]
    assert "pose_ok" in pred and len(pred["pose_ok"]) == len(pred["score"])
    coarse = predict_oriented(model, wrapper, [image], refine=False)[0]
    assert "pose_ok" not in coarse
    # both ways from one run of the detector: the same predictions as two runs
    from loop_core.inference import predict_oriented_ways

    images = [image, read_image(training_toy.image_path(training_toy.scene("toy_01").frames[1]))]
    both = predict_oriented_ways(model, wrapper, iter(images), batch_size=1)
    for refine in (True, False):
        alone = predict_oriented(model, wrapper, images, batch_size=1, refine=refine)
        assert len(both[refine]) == 2
        for a, b in zip(both[refine], alone):
            assert a.keys() == b.keys()
            assert all(np.array_equal(a[k], b[k]) for k in a)


def test_the_ablation_switch_turns_it_off(trained, training_toy):
    model, wrapper, _ = load_model(trained[0], {"pose": {"enabled": False}})
    assert wrapper.pose is not None and not wrapper.refines_poses
    assert wrapper.config.pose["min_score"] == 0.0  # the other pose options are the checkpoint's
    image = read_image(training_toy.image_path(training_toy.scene("toy_01").frames[0]))
    assert "pose_ok" not in predict_oriented(model, wrapper, [image])[0]


def test_training_without_the_stage_and_adding_it_later(training_toy, tmp_path):
    from loop_core.train import add_to_checkpoint

    _train(training_toy, tmp_path, {"pose": {"enabled": False}})
    assert "pose" not in torch.load(tmp_path / "last.ckpt", weights_only=True)
    _, wrapper, _ = load_model(tmp_path / "last.ckpt")
    assert wrapper.pose is None
    out = add_to_checkpoint(tmp_path / "last.ckpt", training_toy.subset(["toy_00"]),
                            tmp_path / "p.ckpt", log=lambda *_: None)
    _, wrapper, _ = load_model(out)
    assert wrapper.refines_poses
    from dataclasses import replace

    from loop_core.data.model import Dataset

    sub = training_toy.subset(["toy_00"])
    other = Dataset([replace(sub.classes[0], name="renamed"), sub.classes[1]], sub.scenes,
                    sub.root, sub.name)
    with pytest.raises(ValueError, match="class table"):
        add_to_checkpoint(tmp_path / "last.ckpt", other, tmp_path / "q.ckpt")


def test_onnx_postprocess_runs_the_same_stage(trained, training_toy, tmp_path):
    from loop_core.export import load_sidecar, postprocess, write_pose_templates

    model, wrapper, meta = load_model(trained[0])
    path = tmp_path / "model.onnx"
    write_pose_templates(path, wrapper.pose.state())
    (tmp_path / "model.loop.json").write_text(__import__("json").dumps(meta))
    sidecar = load_sidecar(path)
    assert sidecar["pose"]["version"] == 1
    image = read_image(training_toy.image_path(training_toy.scene("toy_01").frames[1]))
    with torch.no_grad():
        raw = model([torch.from_numpy(np.ascontiguousarray(image[:, :, ::-1])).permute(2, 0, 1)
                     .float() / 255])[0]
    args = (raw["boxes"].numpy(), raw["labels"].numpy(), raw["scores"].numpy())
    a = postprocess(*args, sidecar, image=image)
    b = wrapper.decode(*args, image=image)
    assert np.allclose(a["obb"], b["obb"]) and np.array_equal(a["pose_ok"], b["pose_ok"])
    assert "pose_ok" not in postprocess(*args, sidecar)


def test_the_export_check_compares_with_the_checkpoint_not_the_sidecar(trained, training_toy,
                                                                       tmp_path):
    """``loop export check=true check_image=``: the PyTorch side decodes with the checkpoint's
    own pose stage, so an export whose sidecar lacks the templates shows as a difference (both
    sides used to read the same sidecar, and agreed)."""
    pytest.importorskip("onnxruntime")
    from loop_core.commands.export import compare_with_onnxruntime
    from loop_core.export import export_onnx, load_sidecar

    model, wrapper, meta = load_model(trained[0])
    model.score_thresh = 0.0  # an untrained detector: keep every candidate (some fits succeed)
    frame = training_toy.image_path(training_toy.scene("toy_01").frames[1])
    h, w = read_image(frame).shape[:2]
    path = export_onnx(model, meta, tmp_path / "model.onnx", height=h, width=w)  # no templates
    diff, n = compare_with_onnxruntime(model, path, load_sidecar(path), h, w, image_path=frame,
                                       wrapper=wrapper)
    assert n > 0 and not diff < 1e-2
    export_onnx(model, meta, path, height=h, width=w, pose=wrapper.pose.state())
    diff, n = compare_with_onnxruntime(model, path, load_sidecar(path), h, w, image_path=frame,
                                       wrapper=wrapper)
    assert n > 0 and diff < 1e-2
