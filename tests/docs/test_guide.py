"""The "Your own parts" guide (docs/guide.md) cannot rot: its commands and Python blocks run here,
as written, on two small videos this test renders and labels the way a user labels in CVAT (one
export per video, frame 0 only). The test appends only options that make training last seconds
(``SPEED``) and turn progress bars off."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pytest.importorskip("onnxruntime")

from bench.uservideo import cvat_xml  # noqa: E402  (what CVAT exports for a video task)
from loop_core.labeling.synthetic import CameraPath, default_parts, photo_table, warped_video  # noqa: E402
from tests import ROOT  # noqa: E402

GUIDE = ROOT / "docs" / "guide.md"
NAMES = ["bracket", "lid", "washer"]
SIZE = (320, 240)
FRAMES = 16

#: what the test adds to each command (speed only: the guide's own options stay as written)
SPEED = {
    "label": ["progress=false", "preview_every=0"],
    "train": ["progress=false", "train=smoke", "train.batch_size=4", "detector.input_size=128",
              "codec.angle_step=30"],
    "predict": ["render=false"],
    "export": ["height=240", "width=320"],
}


def guide_blocks() -> list[tuple[str, str]]:
    """``(language, body)`` of every block marked ``<!-- guide: run -->``, in order."""
    return re.findall(r"<!-- guide: run -->\n```(\w+)\n(.*?)```", GUIDE.read_text(), flags=re.S)


def render_video(path: Path, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A small video of five parts (three part types) on a photo table; frame 0's labels."""
    parts = default_parts(1600, count=5, seed=seed)
    frames = list(warped_video(CameraPath(frames=FRAMES, turn=0.5, scale_end=0.85, wobble=8),
                               frame_size=SIZE, table=photo_table(seed=seed), parts=parts,
                               seed=seed))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, SIZE)
    assert writer.isOpened()
    for frame, _ in frames:
        writer.write(frame)
    writer.release()
    return frames[0][1], np.arange(len(parts)) % len(NAMES)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A user's folder: ``videos/`` and ``labels/`` (one CVAT export per video, both layouts)."""
    work = tmp_path_factory.mktemp("guide")
    (work / "videos").mkdir()
    (work / "labels" / "parts_b").mkdir(parents=True)
    for name, seed, xml in (("parts_a", 1, work / "labels" / "parts_a.xml"),
                            ("parts_b", 2, work / "labels" / "parts_b" / "annotations.xml")):
        obb, cls = render_video(work / "videos" / f"{name}.mp4", seed)
        xml.write_text(cvat_xml(f"My task {name}", NAMES, obb, cls, *SIZE, frames=3))
    return work


def loop(argv: list[str], capsys) -> str:
    """Run one ``loop`` command in this process; its printed output (the run must succeed)."""
    from loop_core.cli import main

    code = main(argv)
    out = capsys.readouterr()
    assert code == 0, f"`loop {' '.join(argv)}` exited {code}:\n{out.out[-3000:]}\n{out.err[-3000:]}"
    return out.out + out.err


def test_the_guide_runs_as_written(workspace, capsys, monkeypatch):
    import torch

    torch.set_num_threads(2)
    monkeypatch.chdir(workspace)
    blocks = guide_blocks()
    assert [lang for lang, _ in blocks] == ["bash", "python", "bash", "bash", "bash", "python",
                                            "python"], "the guide's steps changed: update the test"
    printed = {}
    for lang, body in blocks:
        if lang == "bash":
            for line in body.strip().splitlines():
                argv = shlex.split(line)
                assert argv[0] == "loop", f"guide commands are `loop ...` commands: {line!r}"
                printed[argv[1]] = loop(argv[1:] + SPEED.get(argv[1], []), capsys)
        else:
            exec(compile(body, "docs/guide.md", "exec"), {})
            printed.setdefault("python", []).append(capsys.readouterr().out)

    # label: one export per video, matched by name; the counts add up; the class-table warning
    summary = json.loads((workspace / "data/mine/labeling/summary.json").read_text())
    videos = {v["name"]: v for v in summary["videos"]}
    assert sorted(videos) == ["parts_a", "parts_b"]
    for v in videos.values():
        assert v["frames"] == FRAMES == v["labelled"] + v["accepted"] + v["rejected"]
        assert v["labelled"] == 1 and v["accepted"] >= FRAMES - 2
    assert "classes=loop.yaml" in printed["label"]
    assert "parts_a: 16 frames = 1 labelled + " in printed["python"][0]
    # train: the preset is named; the checkpoint stores the validation's F-maximising threshold
    assert "training yolov3_tiny (plugin yolov3) x LOOP_30" in printed["train"]
    # (a model trained for seconds may find no part right on validation: no threshold then)
    meta = torch.load(workspace / "runs/mine/best.ckpt", weights_only=False)["meta"]
    assert meta["detector_preset"] == "yolov3_tiny"
    stored = meta.get("score_threshold", {}).get("value")
    assert (stored is not None) == ("val F " in printed["train"])
    # predict: the threshold it used and why, a count per image and the summary
    assert (f"score_threshold {stored:g} (auto: it maximised" if stored is not None else
            "score_threshold 0 (auto: this checkpoint stores no validation") in printed["predict"]
    assert len(re.findall(r"^\d{6}\.jpg: \d+ parts?", printed["predict"], flags=re.M)) == FRAMES
    lines = (workspace / "runs/mine/predictions/predictions.jsonl").read_text().splitlines()
    pred_summary = json.loads((workspace / "runs/mine/predictions/summary.json").read_text())
    assert len(lines) == pred_summary["images"] == FRAMES
    assert pred_summary["parts"] == sum(len(json.loads(x)["instances"]) for x in lines)
    # export: the graph, its sidecar (with the threshold) and the onnxruntime check
    sidecar = json.loads((workspace / "runs/mine/model.loop.json").read_text())
    assert sidecar.get("score_threshold") == meta.get("score_threshold")
    assert "onnxruntime vs PyTorch" in printed["export"]
    # the README's ONNX example runs too, on a frame of the user's dataset
    readme = (ROOT / "README.md").read_text()
    onnx_block = re.search(r"\*\*Running the ONNX model\*\*.*?```python\n(.*?)```", readme,
                           re.S).group(1)
    (workspace / "frame.jpg").write_bytes(
        (workspace / "data/mine/scenes/parts_a/images/000000.jpg").read_bytes())
    exec(compile(onnx_block, "README.md", "exec"), {})
