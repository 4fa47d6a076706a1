"""loop_core.views_check and train.check_views: the end of training keeps the wrapper's views
only when they add ``train.views_min_gain`` of validation mAP; otherwise the checkpoint runs on
each frame alone, and the record says why."""

from __future__ import annotations

import pytest

from loop_core.views_check import DEFAULT_MIN_GAIN, note, record, summary


def test_the_views_are_kept_from_the_minimal_gain_on():
    assert DEFAULT_MIN_GAIN == 0.02
    kept = record(["rot90", "rot180", "rot270"], 0.630, 0.716, 100)
    assert kept == {"views": ["rot90", "rot180", "rot270"], "frames": 100, "alone_mAP": 0.63,
                    "views_mAP": 0.716, "gain": 0.086, "min_gain": 0.02, "kept": True}
    assert record(["rot180"], 0.5, 0.5 + DEFAULT_MIN_GAIN, 10)["kept"]
    assert not record(["rot180"], 0.5, 0.5 + DEFAULT_MIN_GAIN - 1e-6, 10)["kept"]
    assert not record(["rot180"], 0.9, 0.8, 10)["kept"]  # views that cost mAP
    assert record(["rot180"], 0.5, 0.51, 10, min_gain=0.0)["kept"]
    assert "kept, at 4x the detector's time" in summary(kept)
    dropped = summary(record(["rot90", "rot180"], 0.948, 0.952, 100))
    assert dropped == ("views checked on 100 validation frames: mAP 0.948 on each frame alone, "
                       "0.952 also seen rot90, rot180 (+0.004 < train.views_min_gain 0.02): the "
                       "model runs on the frame alone (+wrapper.views=[rot90,rot180] at "
                       "prediction to use them)")


def test_the_note_names_the_views_a_prediction_uses():
    check = record(["rot180"], 0.9, 0.91, 20)
    assert note((), check).startswith("views: each image alone: its views (rot180) added +0.010")
    assert note((), None) == "views: each image alone (wrapper.views=[])"
    # views asked for at prediction over a check that dropped them: the views are used, no why
    assert note(("rot180",), check) == ("views: each image also seen rot180 (wrapper.views), "
                                        "its boxes fused: 2x the detector's time; "
                                        "+wrapper.views=[] for the image alone")


@pytest.fixture()
def trained(tmp_path):
    """A one-epoch fixture FCOS on a toy dataset, its wrapper with the default views."""
    from loop_core.model_io import load_model
    from tests.fcos_tiny import train_one_epoch

    toy, cfg, out = train_one_epoch(tmp_path, "fcos_tiny_views")
    assert load_model(out / "best.ckpt")[1].config.views == ("rot90", "rot180", "rot270")
    return toy, cfg, out


@pytest.mark.parametrize("gain, kept", [(0.05, True), (0.01, False)])
def test_check_views_keeps_or_drops_the_views_in_the_checkpoint(trained, monkeypatch, gain,
                                                                  kept):
    """The validation frames predicted alone and with the views (without the pose stage); the
    checkpoint's wrapper keeps the views or runs alone, a reloaded model does the same, and a
    rerun measures the same views again."""
    from loop_core import train
    from loop_core.model_io import load_model, read_checkpoint

    toy, cfg, out = trained
    calls = []

    def fake_predict(model, wrapper, images, batch_size=8, refine=True, views=None):
        images = list(images)
        calls.append((len(images), refine, tuple(views)))
        return [{"views": tuple(views)} for _ in images]

    def fake_score(dataset, wrapper, frames, preds):
        return {"mAP": 0.6 + (gain if preds[0]["views"] else 0.0)}

    monkeypatch.setattr(train, "predict_oriented", fake_predict)
    monkeypatch.setattr(train, "score_frames", fake_score)
    said = []
    rec = train.check_views(out, toy, cfg, log=said.append)
    assert calls == [(2, False, ()), (2, False, ("rot90", "rot180", "rot270"))]
    assert rec["kept"] is kept and rec["frames"] == 2 and rec["gain"] == pytest.approx(gain)
    assert said == [summary(rec)]
    meta = read_checkpoint(out / "best.ckpt")["meta"]
    assert meta["views_check"] == rec
    assert meta["wrapper"]["views"] == (["rot90", "rot180", "rot270"] if kept else [])
    _, wrapper, _ = load_model(out / "best.ckpt")
    assert wrapper.config.views == (("rot90", "rot180", "rot270") if kept else ())
    _, asked, _ = load_model(out / "best.ckpt", wrapper_overrides={"views": ["rot180"]})
    assert asked.config.views == ("rot180",)  # loop predict's override still rules
    calls.clear()
    assert train.check_views(out, toy, cfg, log=said.append)["views"] == rec["views"]
    assert [c[2] for c in calls] == [(), ("rot90", "rot180", "rot270")]
    assert train.check_views(out, toy, train.TrainConfig(views_check=False)) is None


def test_check_views_on_a_real_prediction(trained):
    """Unpatched: both ways run on the real model and the record holds their mAPs."""
    from loop_core import train

    toy, cfg, out = trained
    rec = train.check_views(out, toy, cfg, log=lambda *_: None)
    assert rec["frames"] == 2 and 0 <= rec["alone_mAP"] <= 1 and 0 <= rec["views_mAP"] <= 1
    assert rec["gain"] == pytest.approx(rec["views_mAP"] - rec["alone_mAP"], abs=1e-3)


def test_train_config_refuses_a_wrong_views_option():
    from loop_core.errors import ConfigError
    from loop_core.train import TrainConfig

    assert TrainConfig().views_check and TrainConfig().views_min_gain == DEFAULT_MIN_GAIN
    with pytest.raises(ConfigError, match="views_min_gain"):
        TrainConfig(views_min_gain=-0.1).check()
    with pytest.raises(ConfigError, match="views_check"):
        TrainConfig(views_check="yes").check()


def test_a_comparison_defers_to_the_checkpoint_s_views():
    """``loop compare`` evaluates its model with the wrapper config it trained with: the views
    the training's check decided on are the checkpoint's; other views still override them."""
    from loop_core.views_check import training_overrides

    check = record(["rot90", "rot180", "rot270"], 0.9, 0.91, 10)
    config = {"views": ["rot90", "rot180", "rot270"], "nms_iou": 0.5}
    assert training_overrides(config, check) == {"nms_iou": 0.5}
    assert training_overrides({**config, "views": ["rot180"]}, check)["views"] == ["rot180"]
    assert training_overrides(config, None) == config  # no check: the config's views
    assert training_overrides(None, check) == {}


def test_compare_s_evaluation_reads_the_check_from_the_checkpoint(trained, monkeypatch):
    from omegaconf import OmegaConf

    from loop_core import train
    from loop_core.compare import eval_wrapper

    toy, cfg, out = trained
    monkeypatch.setattr(train, "predict_oriented",
                        lambda m, w, images, *a, **k: [{} for _ in images])
    monkeypatch.setattr(train, "score_frames", lambda *a: {"mAP": 0.5})
    train.check_views(out, toy, cfg, log=lambda *_: None)  # no gain: dropped
    wrapper_cfg = OmegaConf.create({"views": ["rot90", "rot180", "rot270"], "nms_iou": 0.5})
    assert eval_wrapper(out / "best.ckpt", wrapper_cfg) == {"nms_iou": 0.5}
    from loop_core.methods import loop_predictor

    predictor, _ = loop_predictor(out / "best.ckpt",
                                  wrapper_overrides=eval_wrapper(out / "best.ckpt", wrapper_cfg))
    assert predictor.views == ()
