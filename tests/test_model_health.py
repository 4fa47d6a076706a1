"""loop_core.model_health: when a trained model is weak, and what `loop train` and `loop predict`
say about it (on a real model trained for one epoch of two steps)."""

from __future__ import annotations

import sys

import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny  # noqa: E402

from loop_core.model_health import LOW_THRESHOLD, WEAK_FSCORE, problems, warning  # noqa: E402

NAME = "fcos_tiny_health"
GOOD = {"score_threshold": {"value": 0.3, "fscore": 0.93, "precision": 0.95, "recall": 0.91,
                            "epoch": 30},
        "schedule": {"epochs": 30, "train_frames": 600, "val_frames": 150}}


def _with(**stored):
    return {**GOOD, "score_threshold": {**GOOD["score_threshold"], **stored}}


def test_a_good_model_is_not_weak():
    assert problems(GOOD) == [] and warning(GOOD) is None


def test_each_weakness_is_named():
    assert problems({}) == ["its validation found no part right"]
    low_f = problems(_with(fscore=WEAK_FSCORE - 0.01, precision=0.5, recall=0.2))
    assert len(low_f) == 1 and "F-score is 0.79 (precision 0.50, recall 0.20" in low_f[0]
    zero = problems(_with(value=0.0))
    assert len(zero) == 1 and "score >= 0:" in zero[0]
    assert len(problems(_with(value=LOW_THRESHOLD, fscore=0.5))) == 2


def test_the_advice_says_when_training_was_cut_short():
    cut = {**_with(fscore=0.4, epoch=8)}
    text = warning(cut)
    assert text.startswith("WARNING: this model is weak")
    assert "epoch 8 of the 30 planned" in text and "600 training frames" in text
    assert "epoch 30 of" not in warning(_with(fscore=0.4))  # a whole schedule: no such advice
    assert "epoch 12 of the 30" in warning(cut, epochs_done=12)


@pytest.fixture(scope="module")
def one_step_model(training_toy, tmp_path_factory):
    """A model trained for one epoch (two steps) on the toy data: weak by any measure."""
    from loop_core.train import TrainConfig, fit

    register_fcos_tiny(NAME)
    toy = training_toy
    codec, wrapper, meta = fcos_tiny_setup(toy, NAME, 30.0)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    out = tmp_path_factory.mktemp("model")
    cfg = TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2)
    state = fit(model, wrapper, toy.subset(["toy_00"]), cfg, out, meta, progress=False,
                log=lambda *_: None)
    assert state.step >= 1
    return toy, out


def test_train_and_predict_warn_about_a_model_trained_for_one_epoch(one_step_model, compose,
                                                                   capsys, tmp_path):
    import cv2

    from loop_core.commands import predict
    from loop_core.commands.train import warn_if_weak

    toy, out = one_step_model
    warn_if_weak(out)
    said = capsys.readouterr().out
    assert said.startswith("WARNING: this model is weak") and "What helps:" in said
    image = tmp_path / "frame.jpg"
    cv2.imwrite(str(image), cv2.imread(str(toy.image_path(toy.scenes[1].frames[0]))))
    cfg = compose("predict", [f"checkpoint={out / 'best.ckpt'}", f"images={image}",
                              f"out={tmp_path / 'pred'}", "render=false"])
    assert predict.main(cfg) == 0
    printed = capsys.readouterr().out
    assert "WARNING: this model is weak" in printed
    assert printed.index("WARNING") < printed.index("frame.jpg:")  # before the first image


def test_no_warning_without_a_checkpoint(tmp_path, capsys):
    from loop_core.commands.train import warn_if_weak

    warn_if_weak(tmp_path)
    assert capsys.readouterr().out == ""


def test_a_finished_run_whose_best_epoch_is_not_its_last_is_not_told_to_train_longer(tmp_path,
                                                                                     capsys):
    import json

    from loop_core.commands.train import warn_if_weak
    from loop_core.io import atomic_save_torch

    meta = _with(fscore=0.4, epoch=28, source="other tables")
    atomic_save_torch({"model": {}, "meta": meta, "state": {"epoch": 28}}, tmp_path / "best.ckpt")
    warn_if_weak(tmp_path)
    cut = capsys.readouterr().out
    assert "epoch 28 of the 30 planned" in cut  # not finished: it may be told to go on
    (tmp_path / "done.json").write_text(json.dumps({"epoch": 30}))
    warn_if_weak(tmp_path)
    done = capsys.readouterr().out
    assert "weak" in done and "train longer" not in done
    assert "tables it never saw" in done and "a real new table may differ" in done
