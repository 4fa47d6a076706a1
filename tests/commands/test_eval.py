"""`loop eval` (loop_core.commands.eval) runs a LOOP model's pose stage as `loop predict` does:
checked on each scene's first frames and then on every frame (loop_core.pose.shift), each scene
from the stage as trained; `self_check=0` scores the stage as trained."""

from __future__ import annotations

import numpy as np


class _Failing:
    """Three confident detections of class 0 an image, whose fits the stage refuses; records
    whether the stage was off for class 0 at each call."""

    def __init__(self):
        from loop_core.pose.stage import PoseRefiner

        self.pose_refiner = PoseRefiner([None] * 3, [1] * 3, off=[2])
        self.off_at_call = []

    def __call__(self, images):
        self.off_at_call.append(set(self.pose_refiner.off))
        return [{"obb": np.tile([30.0, 20, 12, 6, 0.5], (3, 1)), "cls": np.zeros(3, np.int64),
                 "score": np.full(3, 0.9), "pose_ncc": np.full(3, 0.2),
                 "pose_ok": np.zeros(3, bool)} for _ in images]


def _run(tmp_path, compose, monkeypatch, extra=()):
    from loop_core import methods
    from loop_core.commands import eval as command
    from loop_core.kit.testing import make_toy_dataset

    toy = make_toy_dataset(tmp_path / "toy", scenes=3, frames=4)
    names = toy.class_names
    meta = {"classes": [{"name": n} for n in names],
            "pose_check": {"fits": {"min_score": 0.3, "parts": {
                n: {"accepted": 10, "fitted": 10} for n in names}}}}
    predictor = _Failing()
    monkeypatch.setattr(methods, "loop_predictor", lambda *a, **k: (predictor, meta))
    cfg = compose("eval", [f"checkpoint={tmp_path / 'x.ckpt'}", f"dataset.root={toy.root}",
                           "progress=false", *extra])
    assert command.main(cfg) == 0
    return predictor


def test_eval_checks_the_pose_stage_on_each_scene_as_loop_predict_does(tmp_path, compose,
                                                                      monkeypatch, capsys):
    predictor = _run(tmp_path, compose, monkeypatch)
    out = capsys.readouterr().out
    # two held-out scenes of 4 frames: 12 failing fits each, so class 0 goes off in each
    assert out.count("pose stage off for 1 part(s) from here on: after 4 images") == 2
    assert "toy_01: pose stage off" in out and "toy_02: pose stage off" in out
    # per scene: the check's run from the stage as trained, then the scored run with it off
    assert predictor.off_at_call == [{2}, {0, 2}, {2}, {0, 2}]


def test_eval_self_check_0_scores_the_stage_as_trained(tmp_path, compose, monkeypatch, capsys):
    predictor = _run(tmp_path, compose, monkeypatch, ["self_check=0"])
    assert "pose stage off" not in capsys.readouterr().out
    assert predictor.off_at_call == [{2}, {2}]
