"""`loop servo` end to end: the oracle through the console script, a checkpoint in process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

LOOP = Path(sys.executable).parent / "loop"
SMALL = ["scenes=1", "cell.width=320", "cell.height=240", "cell.parts=[glue,box_brown]",
         "cell.region_mm=[260,200]", "cell.backgrounds=[black]", "servo.max_steps=20",
         "plot_parts=[box_brown]", "strip.part=box_brown"]


def test_loop_servo_oracle_writes_table_plot_and_strip(tmp_path):
    out = subprocess.run([str(LOOP), "servo", "method=oracle", f"out={tmp_path}", *SMALL],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "| box_brown |" in out.stdout and "**overall**" in out.stdout
    data = json.loads((tmp_path / "servo.json").read_text())
    assert data["config"]["detector"]["kind"] == "oracle"
    assert data["config"]["detector"]["flip_prob"] == 0.4
    assert set(data["summary"]) == {"plain", "symmetric"}
    assert len(data["runs"]["symmetric"]) == 2
    for name in ("servo.md", "errors_box_brown.png", "strip.png"):
        assert (tmp_path / name).is_file()


def test_bad_settings_are_errors_that_name_the_file(tmp_path, compose):
    from loop_core.commands import servo as command

    for override, word in (("+servo.law_gain=1", "law_gain"), ("laws=[sym]", "laws"),
                           ("cell.backgrounds=[marble]", "backgrounds"),
                           ("servo.symmetric_parts=[marble]", "symmetric_parts"),
                           ("scenes=[2,-1]", "scenes")):
        cfg = compose("servo", [f"out={tmp_path}", *SMALL, override])
        with pytest.raises(SystemExit, match=f"conf/servo.yaml.*{word}"):
            command.main(cfg)
    cfg = compose("servo", [f"out={tmp_path}", "oracle.flip_prob=2", *SMALL])
    with pytest.raises(SystemExit, match="conf/servo.yaml.*flip_prob"):
        command.main(cfg)



@pytest.mark.parametrize("override, expected", [
    ("servo.k_t=nan", r"servo\.k_t=nan: expected a finite number in \(0, 2\)"),
    ("servo.k_t=3", r"servo\.k_t=3: expected a finite number in \(0, 2\)"),
    ("servo.tol_deg=nan", r"servo\.tol_deg=nan: expected a finite number in \(0, 180\]"),
    ("servo.gate_mm=nan", r"servo\.gate_mm=nan: expected a finite number > 0"),
    ("servo.tol_px=-1", r"servo\.tol_px=-1: expected a finite number in \(0, 1000\]"),
    ("servo.settle=1.5", r"servo\.settle=1\.5: expected a whole number in \[1, 1000\]"),
    ("servo.verify=yes", r"servo\.verify='yes': expected true or false"),
    ("gripper.jaw_tol_mm=nan", r"gripper\.jaw_tol_mm=nan: expected a finite number > 0"),
    ("gripper.heading_tol_deg=120", r"gripper\.heading_tol_deg=120: expected .*\(0, 90\]"),
    ("cell.parts=[]", r"cell\.parts=\[\]: expected part names"),
    ("cell.targets=[clip]", r"cell\.targets: \['clip'\] not among cell\.parts"),
    ("cell.width=0", r"cell\.width=0: expected a whole number in \[16, 8192\]"),
    ("cell.height_mm=-1", r"cell\.height_mm=-1: expected a finite number > 0"),
    ("cell.noise_sigma=nan", r"cell\.noise_sigma=nan: expected a finite number in \[0, 255\]"),
    ("oracle.position_px=nan", r"oracle\.position_px=nan: expected a finite number in \[0, 1000\]"),
])
def test_nonsense_values_are_refused_before_any_run(tmp_path, compose, override, expected):
    """A value not finite, out of range or of the wrong type names the option and its range
    (NaN gains and tolerances used to "succeed" with 0% or 0 runs; ``cell.width=0`` and
    ``height_mm=-1`` gave tracebacks)."""
    from loop_core.commands import servo as command

    cfg = compose("servo", [f"out={tmp_path}", *SMALL, override])
    with pytest.raises(SystemExit, match=f"^conf/servo.yaml: {expected}"):
        command.main(cfg)
    assert not list(tmp_path.iterdir())


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """An untrained tiny detector saved as `loop train` would, for three classes (one of which
    is not a simulator part)."""
    import torch

    from tests import FIXTURE_PLUGIN

    sys.path.insert(0, str(FIXTURE_PLUGIN))
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny

    from loop_core.codec import AngleCodec
    from loop_core.data.model import ClassInfo
    from loop_core.io import atomic_save_torch
    from loop_core.model_io import make_meta
    from loop_core.plugins import default_registry
    from loop_core.wrapper import LoopWrapper

    name = "fcos_tiny_servo"
    registry = default_registry()
    if name not in registry:
        registry.add(name, build_fcos_tiny, CONFIG)
    torch.manual_seed(0)
    torch.set_num_threads(2)
    classes = [ClassInfo("box_brown", 92 / 64, 1, True), ClassInfo("gizmo", 2.0, 1, False),
               ClassInfo("glue", 96 / 30, 1, True)]
    codec = AngleCodec(len(classes), step_deg=30.0)
    wrapper = LoopWrapper(codec, [c.ratio for c in classes], {"score_threshold": 0.0})
    meta = make_meta({**CONFIG, "name": name, "kind": "detector"}, codec, classes, wrapper)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    path = tmp_path / "tiny.ckpt"
    atomic_save_torch({"meta": meta, "model": model.state_dict()}, path)
    return path


def test_checkpoint_detector_and_command_in_process(tiny_checkpoint, tmp_path, compose):
    from loop_core.commands import servo as command
    from loop_core.servo.detectors import checkpoint_detector
    from loop_core.synth.parts import part_index

    det = checkpoint_detector(tiny_checkpoint, score_threshold=0.0)
    out = det(np.full((240, 320, 3), 128, np.uint8))
    assert out["obb"].shape[1] == 5 and len(out["obb"]) == len(out["cls"]) == len(out["score"])
    assert set(out["cls"].tolist()) <= {part_index("box_brown"), part_index("glue")}
    # the model's wrapper options can be overridden, as in `loop eval` (a wrong one is named)
    with pytest.raises(Exception, match="nope"):
        checkpoint_detector(tiny_checkpoint, 0.0, {"nope": 1})
    cfg = compose("servo", [f"checkpoint={tiny_checkpoint}", f"out={tmp_path / 'o'}",
                            "servo.acquire_score=0.0", *SMALL[:-2], "servo.max_steps=2",
                            "plot_parts=[]", "strip=null", "+wrapper.nms_iou=0.3"])
    assert command.main(cfg) == 0
    data = json.loads((tmp_path / "o" / "servo.json").read_text())
    assert data["config"]["detector"]["kind"] == "checkpoint"
    assert data["config"]["detector"]["wrapper"] == {"nms_iou": 0.3}
    assert all(r["steps"] <= 2 for r in data["runs"]["plain"])
    with pytest.raises(SystemExit, match="no such file"):
        checkpoint_detector(tmp_path / "missing.ckpt")


def test_the_dataclass_defaults_are_what_loop_servo_runs(compose):
    """One place for each default: ``ServoConfig()`` is conf/servo.yaml's servo block, and the
    ``servo=paper`` preset is :meth:`ServoConfig.paper`; the cell and the gripper likewise."""
    import dataclasses

    from loop_core.model_io import to_plain
    from loop_core.servo.episode import ServoConfig
    from loop_core.servo.grasp import Gripper
    from loop_core.servo.run import CellConfig

    def tuples(d: dict) -> dict:
        return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

    cfg = compose("servo", [])
    assert ServoConfig(**tuples(to_plain(cfg.servo))) == ServoConfig()
    assert set(to_plain(cfg.servo)) == {f.name for f in dataclasses.fields(ServoConfig)} - {"law"}
    paper = compose("servo", ["servo=paper"])
    assert ServoConfig(**tuples(to_plain(paper.servo))) == ServoConfig.paper()
    assert ServoConfig.paper() != ServoConfig()
    assert ServoConfig.paper().symmetric_parts == ("artifact_orange", "box_brown")
    assert Gripper(**to_plain(cfg.gripper)) == Gripper()
    cell = tuples(to_plain(cfg.cell))
    cell.pop("realism")  # the dataset's own appearance effects, by design
    assert dataclasses.replace(CellConfig(**cell), realism=None) == CellConfig()
