"""The Python API (loop_core.api, issue 39): loop_core.train composes `loop train`'s configs,
loop_core.load(...).predict gives the OBBs `loop predict` writes (checkpoint and ONNX),
loop_core.label is `loop label`; `import loop_core` stays cheap; the README's block runs."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

import loop_core  # noqa: E402
from loop_core.errors import UserError  # noqa: E402
from tests import ROOT  # noqa: E402

#: what makes the training last seconds (tests/docs/test_guide.py's SPEED), and a model that keeps
#: every score (a 2-epoch model scores 1e-4) but few detections (the pose stage's cost), and
#: keeps those the pose stage fails to fit (lowered, unrefined: both kinds in the output)
FAST = ["train=smoke", "train.batch_size=4", "detector.input_size=128"]
KEEP = {"codec.angle_step": 30, "detector.score_threshold": 0.0, "wrapper.score_threshold": 0.0,
        "wrapper.max_detections": 6, "wrapper.pose.on_fail": "lower"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """``(workspace, toy dataset, best.ckpt)``: a model trained through ``loop_core.train``."""
    import torch

    from loop_core.kit.testing import make_toy_dataset

    torch.set_num_threads(2)
    work = tmp_path_factory.mktemp("api")
    toy = make_toy_dataset(work / "toy", frames=6, layout="pair")
    best = loop_core.train(work / "toy", work / "model", "yolov3_tiny", FAST, progress=False,
                           runs_dir=str(work / "runs"), **KEEP)
    return work, toy, best


def test_import_is_cheap_and_the_api_is_exported_lazily():
    code = ("import sys, loop_core\n"
            "assert 'torch' not in sys.modules and 'loop_core.api' not in sys.modules\n"
            "assert {'load', 'train', 'label', 'Model', 'Pose'} <= set(loop_core.__all__)\n"
            "assert {'load', 'train'} <= set(dir(loop_core))\n"
            "loop_core.load, loop_core.label, loop_core.Pose\n"
            "assert 'torch' not in sys.modules, 'the API module imports torch'\n"
            "from loop_core import train\n"           # the training module, as before
            "assert callable(train) and train.train_model and loop_core.train is train\n"
            "import loop_core.train as t\n"
            "assert t is train\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    with pytest.raises(AttributeError):
        loop_core.no_such_name


def test_train_composes_loop_trains_configs(trained):
    from loop_core.model_io import read_checkpoint

    work, _, best = trained
    assert best == work / "model" / "best.ckpt" and best.is_file()
    meta = read_checkpoint(best)["meta"]
    assert meta["detector_preset"] == "yolov3_tiny"  # the preset, as `loop train` records it
    assert meta["codec"]["step_deg"] == 30 and meta["wrapper"]["max_detections"] == 6
    assert meta["detector"]["input_size"] == 128
    from loop_core.api import overrides_list

    assert overrides_list({"train.epochs": 2, "out": "a b", "resume": True}, seed=1) == [
        "train.epochs=2", "out='a b'", "resume=true", "seed=1"]
    assert overrides_list(["train.epochs=2"]) == ["train.epochs=2"]
    # the command line's errors, as errors (never SystemExit)
    with pytest.raises(UserError, match="unknown detector 'nope'"):
        loop_core.train(work / "toy", work / "x", "nope")
    with pytest.raises(UserError, match="dataset.root=.*does not exist"):
        loop_core.train(work / "missing", work / "x", **{"train.epochs": 1})
    assert not (work / "x").exists()


def _cli_predictions(work, image, *options) -> list[dict]:
    from loop_core.cli import main

    out = work / "cli_predictions"
    assert main(["predict", f"checkpoint={work / 'model' / 'best.ckpt'}", f"images={image}",
                 f"out={out}", "render=false", "progress=false", f"runs_dir={work / 'runs'}",
                 *options]) == 0
    return [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]


def _check_against_cli(poses, record):
    cli = record["instances"]
    assert len(poses) == len(cli)
    for pose, inst in zip(poses, cli):
        assert pose.class_name == inst["class"]
        np.testing.assert_allclose(pose.obb, inst["obb"], atol=1e-4)
        assert pose.score == pytest.approx(inst["score"], abs=1e-5)


def test_load_and_predict_give_what_loop_predict_writes(trained, capsys):
    from loop_core.api import Model, Pose
    from loop_core.commands.predict import resolve_threshold
    from loop_core.model_io import read_checkpoint

    work, toy, best = trained
    model = loop_core.load(best)
    assert isinstance(model, Model) and model.class_names == ["plate", "tile"]
    meta = read_checkpoint(best)["meta"]
    assert model.score_threshold == resolve_threshold("auto", meta)[0]
    assert model.refines_poses  # the toy's templates are learnt in training
    assert "weak" in model.warning  # what `loop predict` prints for a 2-epoch model
    path = toy.image_path(toy.scenes[-1].frames[0])
    from_path, from_array = model.predict(str(path)), model(cv2.imread(str(path)))
    assert from_path == from_array and from_path, "the toy model finds nothing at score 0"
    for pose in from_path:
        assert isinstance(pose, Pose) and pose.class_name == model.class_names[pose.class_id]
        assert len(pose.obb) == 5 and all(isinstance(v, float) for v in pose.obb)
        assert 0 <= pose.obb[4] < 2 * np.pi and pose.heading_deg == pytest.approx(
            np.degrees(pose.obb[4]) % 360)
        assert 0 <= pose.score <= 1 and isinstance(pose.refined, bool)
        assert pose.as_dict()["obb"] == list(pose.obb)
    scores = [p.score for p in from_path]
    assert scores == sorted(scores, reverse=True)
    raw = model._predictor([cv2.imread(str(path))])[0]  # the pose stage's own record
    assert [p.refined for p in from_path] == raw["pose_ok"].tolist()
    _check_against_cli(from_path, _cli_predictions(work, path)[0])
    # a per-call threshold: only what scores that much, as `loop predict score_threshold=`
    cut = float(np.median(scores))
    high = model.predict(path, score_threshold=cut)
    assert high and all(p.score >= cut for p in high)
    _check_against_cli(high, _cli_predictions(work, path, f"score_threshold={cut}")[0])
    assert model.predict(path) == from_path  # the default is back
    with pytest.raises(UserError, match="score_threshold"):
        model.predict(path, score_threshold=2)
    with pytest.raises(ValueError, match="BGR"):
        model.predict(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(UserError, match="cannot read image"):
        model.predict(work / "missing.jpg")


def test_load_takes_wrapper_options_as_loop_predict_does(trained):
    """``load(..., wrapper={"pose": {"enabled": False}})``: the detector's own poses, the ones
    ``loop predict +wrapper.pose.enabled=false`` writes."""
    work, toy, best = trained
    model = loop_core.load(best, wrapper={"pose": {"enabled": False}})
    assert not model.refines_poses
    path = toy.image_path(toy.scenes[-1].frames[0])
    poses = model.predict(path)
    assert poses and not any(p.refined for p in poses)
    _check_against_cli(poses, _cli_predictions(work, path, "+wrapper.pose.enabled=false")[0])
    with pytest.raises(UserError, match="nonsense"):
        loop_core.load(best, wrapper={"pose": {"nonsense": 1}})


def test_a_calibrated_model_gives_each_pose_in_table_mm_and_the_robots_frame(trained, tmp_path):
    """``load(..., calibration=, handeye=)``: the poses ``loop predict calibration= handeye=``
    writes (``"table"``, ``"robot"``), each from the part's own pixel box."""
    from loop_core.cell.calibration import Board, Calibration, CalibrationError
    from loop_core.cell.records import add_table_poses

    work, toy, best = trained
    path = toy.image_path(toy.scenes[-1].frames[0])
    h, w = cv2.imread(str(path)).shape[:2]
    scale = np.diag([0.5, 0.5, 1.0])  # 0.5 mm a pixel, the table's origin at the top-left
    calib = Calibration(np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]]),
                        np.zeros(5), (w, h), scale, 0.1, 0.1, Board(9, 6, 25.0), 10,
                        (np.eye(3), np.array([0.0, 0.0, 500.0])))
    calib.save(tmp_path / "calibration.yaml")
    handeye = (np.eye(3), np.array([0.2, -0.1, 0.9]))
    model = loop_core.load(best, calibration=tmp_path / "calibration.yaml", handeye=handeye)
    poses = model.predict(path)
    plain = loop_core.load(best).predict(path)
    assert poses and [p.obb for p in poses] == [p.obb for p in plain]
    want = [{} for _ in poses]
    add_table_poses(want, np.array([p.obb for p in poses]), Calibration.load(
        tmp_path / "calibration.yaml"), "x", (h, w, 3), handeye)
    for pose, expected in zip(poses, want):
        assert pose.table == expected["table"] and pose.robot == expected["robot"]
        assert pose.table["x_mm"] == pytest.approx(0.5 * pose.obb[0], abs=0.01)
        assert pose.as_dict()["table"] == pose.table and "robot" in pose.as_dict()
    assert plain[0].table is None and "table" not in plain[0].as_dict()
    with pytest.raises(UserError, match="handeye=.*needs calibration"):
        loop_core.load(best, handeye=handeye)
    with pytest.raises(CalibrationError):
        loop_core.load(best, calibration=tmp_path / "missing.yaml")
    small = cv2.resize(cv2.imread(str(path)), (w // 2, h // 2))
    with pytest.raises(CalibrationError, match="the calibration's camera"):
        model.predict(small)


def test_an_exported_onnx_model_loads_and_predicts_as_its_runtime(trained):
    """``load("model.onnx")``: the sidecar's classes and threshold, and the poses of the ONNX
    recipe (onnxruntime + ``export.predict_image``: the frame and its views, the pose stage
    included; ``postprocess`` of the frame's own run is ``predict_image`` without views; a
    2-epoch model's tied scores make it a poor match of PyTorch's, which tests/test_export.py
    checks on trained ones)."""
    ort = pytest.importorskip("onnxruntime")
    from loop_core.export import chw_input, export_onnx, load_sidecar, postprocess, predict_image
    from loop_core.model_io import load_model

    work, toy, best = trained
    onnx = work / "model.onnx"
    model, wrapper, meta = load_model(best)
    export_onnx(model, meta, onnx, height=96, width=128, pose=wrapper.pose.state())
    exported, from_ckpt = loop_core.load(onnx), loop_core.load(best)
    assert exported.class_names == from_ckpt.class_names and exported.refines_poses
    assert exported.score_threshold == from_ckpt.score_threshold
    bgr = cv2.imread(str(toy.image_path(toy.scenes[-1].frames[0])))
    session = ort.InferenceSession(str(onnx))
    run = lambda x: session.run(None, {"image": x})  # noqa: E731
    sidecar = load_sidecar(onnx)
    assert sidecar["wrapper"]["views"]
    pred = predict_image(run, sidecar, bgr)
    poses = exported.predict(bgr)
    assert poses and len(poses) == len(pred["score"])
    np.testing.assert_allclose([p.obb for p in poses], pred["obb"], atol=1e-6)
    assert [p.refined for p in poses] == pred["pose_ok"].tolist()
    alone = postprocess(*run(chw_input(bgr)), sidecar, image=bgr)
    np.testing.assert_allclose(predict_image(run, sidecar, bgr, views=())["obb"], alone["obb"])


def test_the_readmes_onnx_recipe_prints_the_poses_that_load_gives(trained, capsys):
    """The README's "Running the ONNX model" block, run as written on an exported model and a
    frame: it prints each kept part's name, centre and heading, the refined poses of
    ``loop_core.load("model.onnx")`` at its threshold."""
    import re

    pytest.importorskip("onnxruntime")
    from loop_core.export import export_onnx
    from loop_core.model_io import load_model

    work, toy, best = trained
    onnx = work / "readme" / "model.onnx"
    onnx.parent.mkdir(exist_ok=True)
    model, wrapper, meta = load_model(best)
    export_onnx(model, meta, onnx, height=96, width=128, pose=wrapper.pose.state())
    frame = toy.image_path(toy.scenes[-1].frames[0])
    readme = (ROOT / "README.md").read_text()
    code = re.search(r"\*\*Running the ONNX model\*\*.*?```python\n(.*?)```", readme, re.S).group(1)
    code = code.replace("runs/mine/model.onnx", str(onnx)).replace('"frame.jpg"', repr(str(frame)))
    capsys.readouterr()
    exec(compile(code, "README.md", "exec"), {})
    printed = [line.split() for line in capsys.readouterr().out.splitlines()]
    poses = loop_core.load(onnx).predict(frame)
    assert poses and len(printed) == len(poses)
    printed.sort(key=lambda words: (words[0], float(words[1])))
    for words, pose in zip(printed, sorted(poses, key=lambda p: (p.class_name, p.obb[0]))):
        assert words[0] == pose.class_name
        np.testing.assert_allclose([float(w) for w in words[1:]],
                                   [pose.obb[0], pose.obb[1], pose.heading_deg], atol=1e-3)


def test_label_is_loop_label(tmp_path):
    from loop_core.data.formats import native
    from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
    from loop_core.labeling.synthetic import CameraPath, photo_table, warped_video

    frames = list(warped_video(CameraPath(frames=6, turn=0.3, scale_end=0.95), frame_size=(320, 240),
                               table=photo_table()))
    video = tmp_path / "videos" / "clip"
    video.mkdir(parents=True)
    for i, (image, _) in enumerate(frames):
        cv2.imwrite(str(video / f"frame_{i}.png"), image)
    first = tmp_path / "first"
    first.mkdir()
    cv2.imwrite(str(first / "clip_000.png"), frames[0][0])
    obb = frames[0][1]
    scene = Scene("clip", [Frame("clip_000.png", 320, 240, obb, np.arange(len(obb)) % 2)])
    native.write_dataset(Dataset([ClassInfo("glue", 2.0), ClassInfo("clip", 1.5)], [scene], first))
    out = loop_core.label(video, first, tmp_path / "data", progress=False, preview_every=0,
                          workers=1)
    assert out == tmp_path / "data" and (out / "dataset.yaml").is_file()
    labelled = native.read_dataset(out)
    assert labelled.class_names == ["glue", "clip"] and len(labelled.scene("clip").frames) >= 2
    with pytest.raises(UserError, match="no such file or folder"):
        loop_core.label(tmp_path / "none", first, tmp_path / "data2")


def test_the_readmes_python_block_runs(trained, monkeypatch, capsys):
    """README.md's "In Python" block, as written, in a user's folder: load and predict run on
    the trained model; the label and train lines are bound to the functions' signatures (the
    test above and the fixture run them for real)."""
    import inspect

    from loop_core import api

    work, toy, best = trained
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## In Python\n.*?```python\n(.*?)```", readme, re.S).group(1)
    user = work / "user"
    (user / "runs" / "mine").mkdir(parents=True)
    (user / "runs" / "mine" / "best.ckpt").symlink_to(best)
    (user / "frame.jpg").symlink_to(toy.image_path(toy.scenes[-1].frames[0]))
    monkeypatch.chdir(user)
    calls = {}

    def bound(fn):
        def check(*args, **kwargs):
            calls[fn.__name__] = inspect.signature(fn).bind(*args, **kwargs)
            return Path(args[1]) / "best.ckpt"
        return check

    monkeypatch.setattr(loop_core, "label", bound(api.label))
    monkeypatch.setattr(loop_core, "train", bound(api.train))
    exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "['plate', 'tile']" in printed
    assert re.search(r"^(plate|tile) \d+\.\d \d+\.\d \d+\.\d ", printed, re.M), printed
    assert set(calls) == {"label", "train"}
    assert "train.epochs" in calls["train"].arguments["options"]


def test_loop_eval_scores_a_users_own_held_out_dataset(trained, compose, tmp_path, capsys):
    """A dataset of the user's own (``loop label`` of a video kept out of training: no simple or
    hard split) is scored whole, and ``loop eval`` says it does so."""
    from loop_core.commands import eval as command
    from loop_core.data.formats import native
    from loop_core.data.model import Dataset, Scene

    work, toy, best = trained
    held = Dataset(list(toy.classes), [Scene("held_out", toy.scenes[-1].frames[:3], {})], toy.root)
    native.write(held, tmp_path / "held")
    cfg = compose("eval", [f"checkpoint={best}", f"dataset.root={tmp_path / 'held'}",
                           f"out={tmp_path / 'eval'}", "progress=false"])
    assert command.main(cfg) == 0
    said = capsys.readouterr().out
    assert "scoring all its 1 scene(s) (held_out" in said and "## model on held_out" in said
    assert (tmp_path / "eval" / "held_out").is_dir()
