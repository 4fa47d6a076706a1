"""loop_core.box_stage.check and train.learn_box_stage: the end of training learns the box
stage and keeps it on only where it adds ``train.box_stage_min_gain`` of validation mAP."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.box_stage.check import DEFAULT_MIN_GAIN, note, record, summary, training_overrides


def test_the_stage_is_kept_on_from_the_minimal_gain():
    assert DEFAULT_MIN_GAIN == 0.0
    kept = record(0.672, 0.85, 100, min_gain=0.01, learnt={"samples": 64})
    assert kept == {"frames": 100, "min_gain": 0.01, "learnt": {"samples": 64},
                    "without_mAP": 0.672, "with_mAP": 0.85, "gain": 0.178, "kept": True}
    assert record(0.5, 0.5, 10)["kept"]  # the default: kept unless it costs validation mAP
    assert not record(0.5, 0.5 - 1e-6, 10)["kept"]
    assert not record(0.5, 0.509, 10, min_gain=0.01)["kept"]
    unmeasured = record(None, None, 0)
    assert unmeasured["kept"] and unmeasured["gain"] is None
    assert summary(unmeasured) == "box stage: no validation frames to check it on: kept"
    assert summary(record(0.9, 0.898, 20)) == (
        "box stage checked on 20 validation frames: mAP 0.900 with the detector's boxes, 0.898 "
        "with the stage's (-0.002 < train.box_stage_min_gain 0): kept off "
        "(+wrapper.boxes.enabled=true at prediction to use it)")
    assert "kept (+wrapper.boxes.enabled=false to skip it)" in summary(kept)


def test_the_note_says_whether_a_prediction_moves_the_boxes():
    assert note(False, None) is None  # a model without a box stage: nothing to say
    check = record(0.6, 0.7, 10)
    assert note(True, check) == ("box stage: each detection moved onto its part (+0.100 "
                                 "validation mAP at training); +wrapper.boxes.enabled=false to "
                                 "skip it")
    assert note(False, record(0.6, 0.599, 10)) == (
        "box stage: off (-0.001 validation mAP at training); +wrapper.boxes.enabled=true to use it")


def test_a_comparison_defers_to_the_checkpoint_s_decision():
    check = record(0.6, 0.601, 10)
    config = {"boxes": {"enabled": True, "iterations": 2}, "nms_iou": 0.5}
    assert training_overrides(config, check) == {"boxes": {"iterations": 2}, "nms_iou": 0.5}
    assert training_overrides({"boxes": {"enabled": False}}, check) == {"boxes": {"enabled": False}}
    assert training_overrides(config, None) == config


@pytest.fixture()
def trained(tmp_path):
    """A one-epoch fixture FCOS on a toy dataset, learning a box stage of 64 crops."""
    from tests.fcos_tiny import train_one_epoch

    return train_one_epoch(tmp_path, "fcos_tiny_boxes", box_stage=True, box_stage_samples=64)


@pytest.mark.parametrize("gain, kept", [(0.05, True), (-0.001, False)])
def test_learn_box_stage_keeps_the_stage_on_or_off_in_the_checkpoint(trained, monkeypatch, gain,
                                                                     kept):
    """The stage is learnt, the validation frames scored with the detector's boxes and with the
    stage's; the checkpoint carries the stage, on or off, and a reloaded model runs it so; an
    override still rules; a rerun learns it again."""
    from loop_core import train
    from loop_core.methods import loop_predictor
    from loop_core.model_io import load_model, read_checkpoint

    toy, cfg, out = trained
    scored = []

    def fake_score(dataset, wrapper, frames, preds):
        scored.append(len(frames))
        return {"mAP": 0.6 + (gain if len(scored) == 2 else 0.0)}

    monkeypatch.setattr(train, "score_frames", fake_score)
    said = []
    rec = train.learn_box_stage(out, toy, cfg, log=said.append, progress=False)
    assert scored == [2, 2]
    assert rec["kept"] is kept and rec["gain"] == pytest.approx(gain)
    assert rec["learnt"]["samples"] == 64
    assert said[-1] == summary(rec) and said[0].startswith("box stage: learnt from")
    ckpt = read_checkpoint(out / "best.ckpt")
    assert ckpt["meta"]["box_check"] == rec and ckpt["boxes"]["version"] == 1
    assert ckpt["meta"]["wrapper"]["boxes"]["enabled"] is kept
    _, wrapper, _ = load_model(out / "best.ckpt")
    assert wrapper.boxes is not None and wrapper.refines_boxes is kept
    predictor, _ = loop_predictor(out / "best.ckpt",
                                  wrapper_overrides={"boxes": {"enabled": not kept}})
    assert (predictor.box_stage is not None) is (not kept)
    assert train.learn_box_stage(out, toy, train.TrainConfig(box_stage=False)) is None


def test_learn_box_stage_on_a_real_prediction(trained):
    """Unpatched: both ways run on the real model, and the stage's boxes are what a loaded
    model's prediction gives."""
    from loop_core import train
    from loop_core.inference import read_image
    from loop_core.model_io import load_model

    toy, cfg, out = trained
    rec = train.learn_box_stage(out, toy, cfg, log=lambda *_: None, progress=False)
    assert rec["frames"] == 2 and 0 <= rec["without_mAP"] <= 1 and 0 <= rec["with_mAP"] <= 1
    _, wrapper, _ = load_model(out / "best.ckpt", {"boxes": {"enabled": True}})
    image = read_image(toy.image_path(toy.scenes[0].frames[0]))
    raw = (np.array([[20.0, 20, 60, 44], [70, 40, 110, 80]]), np.array([0, 5]), np.array([0.9, 0.5]))
    own = wrapper.decode(*raw)  # no image: the detector's boxes
    moved = wrapper.decode(*raw, image=image)
    boxes, probs = wrapper.boxes.refine(image, own["obb"], own["cls"])
    assert wrapper.boxes.num_classes == toy.num_classes and np.all((probs > 0) & (probs < 1))
    rescored = own["score"] * probs ** 0.25  # boxes.class_weight
    order = np.argsort(-rescored, kind="stable")
    np.testing.assert_allclose(moved["obb"], boxes[order])
    np.testing.assert_allclose(moved["score"], rescored[order])
    np.testing.assert_array_equal(moved["cls"], own["cls"][order])
    assert not np.allclose(moved["obb"], own["obb"][order])
    # the views' path moves the fused boxes the same way, with and without the pose stage
    both = wrapper.predict_views([image], lambda images: [raw for _ in images], views=(),
                                 refines=(False,))
    np.testing.assert_allclose(both[False][0]["obb"], moved["obb"])
    wrapper.boxes.config.class_weight = 0.0  # the scores kept
    np.testing.assert_array_equal(wrapper.decode(*raw, image=image)["score"], own["score"])
    wrapper.boxes.config.enabled = False
    np.testing.assert_array_equal(wrapper.decode(*raw, image=image)["obb"], own["obb"])


def test_train_config_refuses_a_wrong_box_stage_option():
    from loop_core.errors import ConfigError
    from loop_core.train import TrainConfig

    assert not TrainConfig().box_stage and TrainConfig().box_stage_min_gain == DEFAULT_MIN_GAIN
    with pytest.raises(ConfigError, match="box_stage_samples"):
        TrainConfig(box_stage_samples=0).check()
    with pytest.raises(ConfigError, match="box_stage_min_gain"):
        TrainConfig(box_stage_min_gain=-1).check()
    with pytest.raises(ConfigError, match="train.box_stage="):
        TrainConfig(box_stage="yes").check()


def test_the_default_preset_learns_it_and_the_demo_s_does_not():
    from loop_core.config import compose
    from loop_core.train import TrainConfig

    assert TrainConfig.from_mapping(compose("train", []).train).box_stage
    assert not TrainConfig.from_mapping(compose("train", ["train=cpu"]).train).box_stage
