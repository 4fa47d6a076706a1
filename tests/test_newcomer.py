"""The newcomer's path (issue 20), point by point: predict's threshold, counts and hint; one CVAT
export per video; the dataset.root error; the class-table warning; label counts that add up; the
detector preset's name; the pixel convention and the ONNX usage where a user looks for them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from loop_core.data.model import ClassInfo
from loop_core.paths import conf_dir

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
FORMATS = (ROOT / "docs" / "formats.md").read_text()


# -- 1. loop predict: threshold from validation, counts, summary, hint ------------------------------

def _result(gt_scores_tp, fp_scores):
    """An evaluate() result: one image, one class; a TP per score in ``gt_scores_tp``."""
    from loop_core.evaluation import evaluate

    n = len(gt_scores_tp)
    gts = [{"obb": np.array([[20.0 + 40 * i, 20, 20, 10, 0] for i in range(n)]),
            "cls": np.zeros(n, int)}]
    obb = [[20.0 + 40 * i, 20, 20, 10, 0] for i in range(n)]
    obb += [[20.0 + 40 * i, 200, 20, 10, 0] for i in range(len(fp_scores))]  # on nothing: FPs
    preds = [{"obb": np.array(obb), "cls": np.zeros(len(obb), int),
              "score": np.array(list(gt_scores_tp) + list(fp_scores))}]
    return evaluate(gts, preds, 1)


def test_best_score_threshold_maximises_pooled_f():
    from loop_core.evaluation import best_score_threshold

    # 4 right detections scored 0.12-0.3, 6 wrong ones under 0.06: keep score >= 0.1
    best = best_score_threshold(_result([0.3, 0.2, 0.15, 0.12], [0.05, 0.04, 0.03, 0.02, 0.02, 0.02]))
    assert best["score_threshold"] == pytest.approx(0.1)
    assert best["fscore"] == pytest.approx(1.0) and best["recall"] == pytest.approx(1.0)
    # a threshold of 0.3 (the old default) would have kept one of the four
    assert best_score_threshold(_result([], [0.5])) is None  # no ground truth
    assert best_score_threshold(_result([0.0], [])) is not None


def test_best_score_threshold_is_none_without_a_true_positive():
    from loop_core.evaluation import best_score_threshold, evaluate

    gts = [{"obb": np.array([[20.0, 20, 20, 10, 0]]), "cls": np.array([0])}]
    preds = [{"obb": np.array([[200.0, 200, 20, 10, 0]]), "cls": np.array([0]),
              "score": np.array([0.9])}]
    assert best_score_threshold(evaluate(gts, preds, 1)) is None


def test_training_stores_the_threshold_in_the_epoch_record_and_meta():
    from loop_core.train import _store_score_threshold

    meta, record = {}, {"epoch": 3}
    # F = 1 for every threshold from 0.05 to 0.2: the middle of that run
    _store_score_threshold(meta, record, _result([0.3, 0.2], [0.02]))
    assert record["val_score_threshold"] == pytest.approx(0.1)
    assert meta["score_threshold"]["value"] == pytest.approx(0.1)
    assert meta["score_threshold"]["epoch"] == 3 and meta["score_threshold"]["fscore"] == 1.0
    record = {"epoch": 4}  # a later epoch that finds nothing right carries no threshold
    _store_score_threshold(meta, record, _result([], [0.4]))
    assert "score_threshold" not in meta and "val_score_threshold" not in record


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


def _run_predict(tmp_path, compose, monkeypatch, capsys, threshold, meta, predictor=None):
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
                              "batch_size=2"])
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
    tests/test_pose.py), never lowered."""
    from loop_core.pose.stage import PoseConfig, PoseRefiner

    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([], [], PoseConfig(min_score=0.0))
    _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert predictor.pose_refiner.config.min_score == 0.3
    predictor = _FakePredictor()
    predictor.pose_refiner = PoseRefiner([], [], PoseConfig(min_score=0.5))
    _run_predict(tmp_path, compose, monkeypatch, capsys, 0.3, META, predictor)
    assert predictor.pose_refiner.config.min_score == 0.5


def test_predict_default_threshold_is_auto():
    from omegaconf import OmegaConf

    assert OmegaConf.load(conf_dir() / "predict.yaml").score_threshold == "auto"


# -- 2. one CVAT export per video, matched by name -----------------------------------------------

def _cvat(path: Path, task: str, boxes: list[tuple[str, float, float]], labels: list[str]):
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "".join(f'<box label="{n}" xtl="{x - 20}" ytl="{y - 10}" xbr="{x + 20}" ybr="{y + 10}" '
                   f'rotation="30"></box>' for n, x, y in boxes)
    lab = "".join(f"<label><name>{n}</name></label>" for n in labels)
    path.write_text(f'<?xml version="1.0"?><annotations><meta><task><name>{task}</name>'
                    f'<labels>{lab}</labels></task></meta><image id="0" name="frame_000000" '
                    f'width="320" height="240">{body}</image></annotations>')


def test_one_cvat_export_per_video_matched_by_name(tmp_path):
    from loop_core.labeling import first_labels

    labels = tmp_path / "labels"
    _cvat(labels / "wood_00.xml", "task one", [("glue", 50, 60), ("clip", 150, 60)], ["glue", "clip"])
    # another task lists its labels in another order, and comes as an unzipped folder
    _cvat(labels / "wood_01" / "annotations.xml", "task two", [("clip", 70, 80)], ["clip", "glue"])
    _cvat(labels / "wood_02.xml", "task three", [("glue", 90, 100)], ["glue", "clip"])
    ds = first_labels.load_dataset(labels)
    assert [c.name for c in ds.classes] == ["glue", "clip"]
    picked = first_labels.pick(ds, ["wood_00", "wood_01", "wood_02"])
    assert picked["wood_00"].cls.tolist() == [0, 1]
    assert picked["wood_01"].cls.tolist() == [1]       # "clip" in the merged table
    assert picked["wood_02"].obb[0, :2].tolist() == [90.0, 100.0]
    assert picked["wood_00"].obb[0, 4] == pytest.approx(np.radians(30))
    with pytest.raises(ValueError, match="one export per video"):
        first_labels.pick(ds, ["wood_03"])


def test_a_single_cvat_export_still_reads_as_before(tmp_path):
    from loop_core.labeling import first_labels

    _cvat(tmp_path / "one" / "annotations.xml", "wood_00", [("glue", 50, 60)], ["glue"])
    assert first_labels.find_exports(tmp_path / "one") == []
    picked = first_labels.pick(first_labels.load_dataset(tmp_path / "one"), ["anything"])
    assert len(picked["anything"].obb) == 1


def test_exports_with_conflicting_class_tables_name_the_fix(tmp_path):
    from loop_core.data.formats._common import sidecar_text
    from loop_core.data.model import Dataset
    from loop_core.labeling import first_labels

    for name, textured in (("a", True), ("b", False)):
        _cvat(tmp_path / name / "annotations.xml", name, [("glue", 50, 60)], ["glue"])
        (tmp_path / name / "loop.yaml").write_text(sidecar_text(
            Dataset([ClassInfo("glue", 2.0, 1, textured)], [], tmp_path, name)))
    with pytest.raises(ValueError, match="classes=loop.yaml"):
        first_labels.load_dataset(tmp_path)


# -- 3. dataset.root ---------------------------------------------------------------------------

def test_train_without_a_dataset_names_dataset_root(tmp_path, compose):
    from loop_core.commands import train

    cfg = compose("train", [f"dataset.root={tmp_path / 'nothing'}"])
    with pytest.raises(SystemExit) as exc:
        train.main(cfg)
    message = str(exc.value.code)
    assert f"dataset.root={tmp_path / 'nothing'} does not exist" in message
    assert "loop train dataset.root=" in message and "loop label" in message
    from loop_core.commands import eval as eval_command

    (tmp_path / "empty").mkdir()
    cfg = compose("eval", [f"dataset.root={tmp_path / 'empty'}", "method=sift"])
    with pytest.raises(SystemExit, match=r"dataset.root=.*empty holds no dataset.yaml"):
        eval_command.main(cfg)


# -- 5. parts imported with names only ---------------------------------------------------------

def test_names_only_class_table_warns_and_names_the_option(tmp_path):
    from loop_core.data.formats._common import sidecar_text
    from loop_core.data.model import Dataset
    from loop_core.labeling import first_labels

    xml = tmp_path / "labels" / "wood_00.xml"
    _cvat(xml, "t", [("glue", 50, 60)], ["glue"])
    ds = first_labels.load_dataset(xml)
    assert not ds.classes[0].textured
    (warning,) = first_labels.class_table_warnings(xml, ds)
    assert "untextured" in warning and "classes=loop.yaml" in warning
    # a class table with rows (given, or beside the labels) says it: no warning
    table = tmp_path / "table.yaml"
    table.write_text(sidecar_text(Dataset([ClassInfo("glue", 2.0, 1, False)], [], tmp_path, "x")))
    assert first_labels.class_table_warnings(xml, ds, classes=str(table)) == []
    assert first_labels.class_table_warnings(xml, ds, classes=["glue"]) != []
    (xml.parent / "loop.yaml").write_text(table.read_text())
    assert first_labels.class_table_warnings(xml, ds) == []


# -- 6. the labelling summary's counts add up --------------------------------------------------

def test_label_summary_counts_add_up():
    from loop_core.labeling.quality import ACCEPTED, LABELLED, REJECTED, QualityRecord, summarize

    records = [QualityRecord(0, LABELLED)] + [QualityRecord(i, ACCEPTED) for i in range(1, 8)]
    records += [QualityRecord(8, REJECTED, reason="blurred")]
    s = summarize(records)
    assert (s["frames"], s["labelled"], s["accepted"], s["rejected"]) == (9, 1, 7, 1)
    assert s["frames"] == s["labelled"] + s["accepted"] + s["rejected"]
    assert s["accepted_fraction"] == pytest.approx(8 / 9)


# -- 10. the detector preset names the run -----------------------------------------------------

def test_train_names_the_detector_preset(compose):
    from hydra.core.hydra_config import HydraConfig

    from loop_core.commands._common import detector_preset
    from loop_core.commands.train import default_out

    cfg = compose("train", [])
    assert cfg.out is None and cfg.detector.name == "yolov3"
    assert detector_preset(cfg) == "yolov3"  # outside a Hydra run: the plugin's name
    from loop_core.config import compose as loop_compose

    full = loop_compose("train", ["codec.angle_step=20"], return_hydra_config=True)
    HydraConfig.instance().set_config(full)
    try:
        assert detector_preset(full) == "yolov3_tiny"
        assert default_out(full, detector_preset(full)) == "runs/models/yolov3_tiny_20"
    finally:
        HydraConfig.instance().cfg = None


# -- 8, 9. where a user looks: the README and the formats doc ---------------------------------

def test_readme_links_the_guide_and_shows_onnx_usage():
    assert "(docs/guide.md)" in README
    block = re.search(r"\*\*Running the ONNX model\*\*.*?```python\n(.*?)```", README, re.S)
    assert block, "the README's ONNX example is missing"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 12
    assert "postprocess" in code and "load_sidecar" in code and "InferenceSession" in code


def test_pixel_convention_is_stated_where_label_writers_look():
    readme, formats = (" ".join(t.split()) for t in (README, FORMATS))
    assert "the top-left pixel's centre is `(0.5, 0.5)`" in readme and "add 0.5 to x and y" in readme
    assert "the top-left pixel's centre is `(0.5, 0.5)`" in formats and "at +0.5" in formats


def test_the_documented_opencv_recipe_gives_loop_boxes():
    """The formats doc's recipe (OpenCV pixel centres at whole numbers -> +0.5) on masks whose
    pixels are exactly those of a known part: the shifted box is the closer one."""
    import math

    import cv2

    from loop_core.geometry import iou_matrix

    recipe = re.search(r"# from OpenCV.*?\n```", FORMATS, re.S).group(0).rstrip("`")
    for truth in ([100.3, 80.7, 60, 24, 0.4], [100, 80, 40, 20, 1.2], [101, 79, 30, 30, 2.5]):
        cx, cy, w, h, t = truth
        xs, ys = np.meshgrid(np.arange(200) + 0.5, np.arange(160) + 0.5)  # LOOP pixel centres
        u = (xs - cx) * np.cos(t) + (ys - cy) * np.sin(t)
        v = -(xs - cx) * np.sin(t) + (ys - cy) * np.cos(t)
        mask = ((np.abs(u) <= w / 2) & (np.abs(v) <= h / 2)).astype(np.uint8)
        scope = {"cv2": cv2, "math": math, "mask": mask}
        exec(recipe, scope)
        shifted = iou_matrix(np.array([scope["obb"]]), np.array([truth]))[0, 0]
        raw = iou_matrix(np.array([[scope["cx"], scope["cy"], scope["w"], scope["h"],
                                    math.radians(scope["angle"])]]), np.array([truth]))[0, 0]
        assert shifted > 0.98 and shifted > raw + 0.02
