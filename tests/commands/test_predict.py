"""`loop predict` (loop_core.commands.predict): the score threshold from validation (auto, the
default) or given, the parts counted per image and in a summary, the hint when most detections
sit under the threshold, the pose stage refining only what is written, and a file that is no
video."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loop_core.errors import UserError
from loop_core.paths import conf_dir


def test_resolve_threshold():
    from loop_core.commands.predict import FALLBACK_THRESHOLD, resolve_threshold

    stored = {"score_threshold": {"value": 0.15, "fscore": 0.8, "epoch": 7}}
    assert resolve_threshold("auto", stored)[0] == 0.15
    assert "epoch 7" in resolve_threshold("auto", stored)[1]
    assert resolve_threshold("auto", {})[0] == FALLBACK_THRESHOLD
    assert "predates" in resolve_threshold(None, {})[1]
    assert resolve_threshold(0.3, stored) == (0.3, "given")
    for bad in ("high", 1.5, -0.1):
        with pytest.raises(SystemExit, match="score_threshold"):
            resolve_threshold(bad, stored)


class _FakePredictor:
    """Three images: scores given per image, all of class 0 or 1."""

    SCORES = [[0.9, 0.25, 0.2, 0.1], [0.15, 0.12], []]

    def __call__(self, images):
        out = []
        for _ in images:
            s = np.array(self.SCORES[len(self.seen)] if len(self.seen) < 3 else [], float)
            self.seen.append(len(s))
            out.append({"obb": np.tile([50.0, 40, 20, 10, 0.5], (len(s), 1)),
                        "cls": np.arange(len(s)) % 2, "score": s})
        return out

    def __init__(self):
        self.seen = []


def _run_predict(tmp_path, compose, monkeypatch, capsys, threshold, meta, predictor=None,
                 extra=()):
    import cv2

    from loop_core import methods
    from loop_core.commands import predict

    images = tmp_path / "images"
    images.mkdir(exist_ok=True)
    for i in range(3):
        cv2.imwrite(str(images / f"im_{i}.jpg"), np.full((80, 100, 3), 120, np.uint8))
    predictor = predictor or _FakePredictor()
    monkeypatch.setattr(methods, "loop_predictor", lambda *a, **k: (predictor, meta))
    cfg = compose("predict", [f"checkpoint={tmp_path / 'x.ckpt'}", f"images={images}",
                              f"out={tmp_path / 'out'}", f"score_threshold={threshold}",
                              "batch_size=2", *extra])
    assert predict.main(cfg) == 0
    return capsys.readouterr().out, json.loads((tmp_path / "out" / "summary.json").read_text())


META = {"classes": [{"name": "glue", "ratio": 2.0}, {"name": "clip", "ratio": 1.0}],
        "score_threshold": {"value": 0.1, "fscore": 0.9, "epoch": 4}}


def test_predict_prints_counts_per_image_a_summary_and_uses_the_stored_threshold(
        tmp_path, compose, monkeypatch, capsys):
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", META)
    assert "score_threshold 0.1 (auto: it maximised the F-score (0.900)" in out
    assert "im_0.jpg: 4 parts (clip 2, glue 2)" in out
    assert "im_1.jpg: 2 parts (clip 1, glue 1)" in out and "im_2.jpg: 0 parts" in out
    assert summary["images"] == 3 and summary["parts"] == 6
    assert summary["per_class"] == {"glue": 3, "clip": 3}
    assert summary["parts_per_image"] == {"mean": 2.0, "min": 0, "max": 4}
    assert "3 images, 6 parts" in out and "\nhint:" not in out
    lines = (tmp_path / "out" / "predictions.jsonl").read_text().splitlines()
    assert [len(json.loads(x)["instances"]) for x in lines] == [4, 2, 0]


def test_predict_hints_when_most_scores_sit_under_the_threshold(tmp_path, compose, monkeypatch,
                                                                capsys):
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META)
    assert summary["parts"] == 1 and summary["under_threshold"] == 5
    assert "im_0.jpg: 1 part (glue 1); 3 under the threshold" in out
    hint = next(line for line in out.splitlines() if line.startswith("hint:"))
    assert "5 of 6 detections" in hint and "score_threshold=auto (0.1," in hint
    # the validation's own threshold gets no hint, even with most detections under it
    stored_high = {**META, "score_threshold": {"value": 0.3, "fscore": 0.9, "epoch": 4}}
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", stored_high)
    assert summary["under_threshold"] == 5 and "\nhint:" not in out
    # without a stored threshold the hint proposes the hidden detections' median score
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, {"classes": META["classes"]})
    assert "try score_threshold=0.15," in out


def test_predict_refines_only_what_it_outputs(tmp_path, compose, monkeypatch, capsys):
    """The pose stage's ``min_score`` is raised to predict's threshold (the same poses written,
    tests/pose/test_pose.py), never lowered."""
    from loop_core.pose.stage import PoseConfig, PoseRefiner

    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([], [], PoseConfig(min_score=0.0))
    _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert predictor.pose_refiner.config.min_score == 0.3
    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([], [], PoseConfig(min_score=0.5))
    _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert predictor.pose_refiner.config.min_score == 0.5


def test_predict_says_which_parts_keep_the_detector_s_poses(tmp_path, compose, monkeypatch,
                                                             capsys):
    """The parts the end-of-training check switched the pose stage off for are named (their
    poses are the detector's); nothing is said when the stage is on for every part."""
    from loop_core.pose.stage import PoseRefiner

    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([None, None], [1, 1], off=[1])
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert "pose stage off for 1 of 2 parts (clip): the check at the end of training" in out
    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([None, None], [1, 1], off=[0, 1])
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert "pose stage off for 2 of 2 parts (every part)" in out
    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([None, None], [1, 1])
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert "pose stage off" not in out


class _FittingPredictor:
    """Three confident glue detections an image whose fits the stage refuses while ``refuse``,
    with a pose stage; it records whether the stage was off for glue at each call."""

    def __init__(self):
        from loop_core.pose.stage import PoseRefiner

        self.pose_refiner = PoseRefiner([None, None], [1, 1])
        self.glue_off, self.sizes = [], []

    def __call__(self, images):
        self.glue_off.append(0 in self.pose_refiner.off)
        self.sizes.append(len(images))
        return [{"obb": np.tile([50.0, 40, 20, 10, 0.5], (3, 1)), "cls": np.zeros(3, np.int64),
                 "score": np.full(3, 0.9), "pose_ncc": np.full(3, 0.2),
                 "pose_ok": np.zeros(3, bool)} for _ in images]


def test_predict_checks_the_pose_stage_on_its_first_images(tmp_path, compose, monkeypatch,
                                                           capsys):
    """A part whose confident fits the stage accepted on the validation frames and refuses on
    the new images keeps the detector's poses for the run, and the log says why; a checkpoint
    without the record runs no check."""
    fits = {"min_score": 0.3, "parts": {"glue": {"accepted": 40, "fitted": 50},
                                        "clip": {"accepted": 9, "fitted": 10}}}
    meta = {**META, "pose_check": {"fits": fits}}
    predictor = _FittingPredictor()
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", meta, predictor)
    assert "pose stage off for 1 part(s) from here on: after 3 images" in out
    assert "glue 0/9 against 40/50" in out
    # the check's runs with the stage on, then every image written with it off for glue
    assert predictor.glue_off == [False, False, True, True]
    assert summary["parts"] == 9 and summary["pose_stage_off_here"] == {"glue": 3}
    # nothing switched off: the check's own predictions are written, the model not run twice
    steady = {**META, "pose_check": {"fits": {"min_score": 0.3, "parts": {
        "glue": {"accepted": 0, "fitted": 50}, "clip": {"accepted": 0, "fitted": 0}}}}}
    predictor = _FittingPredictor()
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", steady, predictor)
    assert "from here on" not in out and predictor.glue_off == [False, False]
    assert summary["parts"] == 9 and summary["pose_stage_off_here"] == {}
    predictor = _FittingPredictor()
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", META, predictor)
    assert "from here on" not in out and predictor.glue_off == [False, False]


def test_predict_default_threshold_is_auto():
    from omegaconf import OmegaConf

    assert OmegaConf.load(conf_dir() / "predict.yaml").score_threshold == "auto"


def test_a_file_that_is_no_video_is_a_user_error(tmp_path):
    from loop_core.commands.predict import frames_of

    not_video = tmp_path / "notes.mp4"
    not_video.write_bytes(b"hello")
    with pytest.raises(UserError, match="notes.mp4"):
        list(frames_of(not_video))


def test_predict_passes_wrapper_options_over_the_checkpoints(tmp_path, compose, monkeypatch):
    """``+wrapper.pose.enabled=false`` (as ``loop eval``'s): the checkpoint's wrapper with that
    option changed; without one, the checkpoint's own wrapper."""
    import cv2

    from loop_core import methods
    from loop_core.commands import predict

    cv2.imwrite(str(tmp_path / "im.jpg"), np.full((80, 100, 3), 120, np.uint8))
    seen = []

    def loop_predictor(checkpoint, batch_size=8, wrapper_overrides=None, device=None):
        seen.append(wrapper_overrides)
        return _FakePredictor(), META

    monkeypatch.setattr(methods, "loop_predictor", loop_predictor)
    base = [f"checkpoint={tmp_path / 'x.ckpt'}", f"images={tmp_path / 'im.jpg'}", "render=false"]
    assert predict.main(compose("predict", base + [f"out={tmp_path / 'a'}"])) == 0
    assert predict.main(compose("predict", base + [f"out={tmp_path / 'b'}",
                                                   "+wrapper.pose.enabled=false",
                                                   "+wrapper.pose.on_fail=keep"])) == 0
    assert seen[0] is None
    assert {k: dict(v) for k, v in dict(seen[1]).items()} == {"pose": {"enabled": False,
                                                                      "on_fail": "keep"}}


def test_predict_says_which_views_each_image_is_seen_in(tmp_path, compose, monkeypatch, capsys):
    predictor = _FakePredictor()
    predictor.views = ("rot90", "rot180", "rot270")
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", META, predictor)
    assert ("views: each image also seen rot90, rot180, rot270 (wrapper.views), its boxes fused: "
            "4x the detector's time; +wrapper.views=[] for the image alone") in out
    predictor = _FakePredictor()
    predictor.views = ()
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", META, predictor)
    assert "views: each image alone (wrapper.views=[])" in out
    # the training's views check left the model on the frame alone: the line says why and how
    from loop_core.views_check import record

    check = record(["rot90", "rot180", "rot270"], 0.930, 0.934, 100)
    predictor = _FakePredictor()
    predictor.views = ()
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto",
                          {**META, "views_check": check}, predictor)
    assert ("views: each image alone: its views (rot90, rot180, rot270) added +0.004 validation "
            "mAP at training, under 0.02; +wrapper.views=[rot90,rot180,rot270] to use them") in out
    kept = record(["rot180"], 0.630, 0.697, 100)
    predictor = _FakePredictor()
    predictor.views = ("rot180",)
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto",
                          {**META, "views_check": kept}, predictor)
    assert "also seen rot180 (wrapper.views) (validation mAP +0.067 with them), its boxes" in out


def test_predict_says_whether_the_box_stage_moves_the_boxes(tmp_path, compose, monkeypatch,
                                                              capsys):
    import types

    from loop_core.box_stage.check import record
    from loop_core.box_stage.stage import BoxConfig

    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto", META, _FakePredictor())
    assert "box stage" not in out  # a model without one: nothing said
    predictor = _FakePredictor()
    predictor.box_stage = types.SimpleNamespace(config=BoxConfig())  # a stage that runs
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto",
                          {**META, "box_check": record(0.716, 0.726, 100)}, predictor)
    assert ("box stage: each detection moved onto its part (+0.010 validation mAP at training); "
            "+wrapper.boxes.enabled=false to skip it") in out
    predictor = _FakePredictor()
    predictor.box_stage = None  # switched off
    out, _ = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto",
                          {**META, "box_check": record(0.716, 0.7, 100)}, predictor)
    assert "box stage: off (-0.016 validation mAP at training); +wrapper.boxes.enabled=true" in out


def test_predict_runs_the_model_once_an_image_when_the_check_ends_inside_a_batch(
        tmp_path, compose, monkeypatch, capsys):
    """``self_check=1`` with batches of 2: the first batch writes the check's prediction of its
    first image and predicts only its second; every image is predicted once and counted once."""
    fits = {"min_score": 0.3, "parts": {"glue": {"accepted": 0, "fitted": 50},
                                        "clip": {"accepted": 0, "fitted": 0}}}
    predictor = _FittingPredictor()
    out, summary = _run_predict(tmp_path, compose, monkeypatch, capsys, "auto",
                                {**META, "pose_check": {"fits": fits}}, predictor,
                                ["self_check=1"])
    assert predictor.sizes == [1, 1, 1]
    assert summary["images"] == 3 and summary["parts"] == 9
    assert summary["pose_stage_off_here"] == {}
