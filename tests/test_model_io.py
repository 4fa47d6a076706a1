"""loop_core.model_io: a checkpoint is loaded with ``weights_only`` (a crafted pickle never runs,
in the library and through ``loop predict/eval/export/servo``; garbage is one line, and so is a
checkpoint of a detector not installed here), what LOOP writes loads that way, its pose entry is
checked before the stage is built, its class table against the dataset's, the codec and wrapper
options when they are made."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny  # noqa: E402

from loop_core.errors import CheckpointError, ConfigError  # noqa: E402
from loop_core.model_io import load_model, read_checkpoint  # noqa: E402
from loop_core.train import TrainConfig, fit  # noqa: E402

NAME = "fcos_tiny_model_io"
LOOP = Path(sys.executable).parent / "loop"
#: 4 frames a scene: every test here trains its own model first
TRAINING_TOY = {"frames": 4}


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_fcos_tiny(NAME)


def _setup(toy, step=30.0):
    return fcos_tiny_setup(toy, NAME, step)


def _train(toy, out, epochs, resume=False, step=30.0):
    codec, wrapper, meta = _setup(toy, step)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=epochs, freeze_backbone_epochs=1, batch_size=2, val_fraction=0.5,
                      val_max_frames=2)
    return fit(model, wrapper, toy.subset(["toy_00"]), cfg, out, meta, resume=resume,
               progress=False, log=lambda *_: None)


class _Evil:
    """Unpickling this runs ``touch <marker>``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(tmp_path: Path) -> tuple[list[Path], Path]:
    marker = tmp_path / "PWNED"
    evil_torch = tmp_path / "evil_torch.ckpt"
    torch.save({"model": {}, "meta": _Evil(marker)}, evil_torch)  # a zip that torch.load opens
    evil_pickle = tmp_path / "evil_pickle.ckpt"
    evil_pickle.write_bytes(pickle.dumps(_Evil(marker)))       # a bare legacy pickle
    # prove the crafted files are real: a plain unpickle would create the marker
    assert not marker.exists()
    return [evil_torch, evil_pickle], marker


# -- no file that LOOP reads runs code; a non-checkpoint is one line ------------------------------

def test_crafted_pickles_are_refused_without_running(tmp_path):
    files, marker = _crafted(tmp_path)
    for path in files:
        with pytest.raises(CheckpointError) as err:
            load_model(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)
        assert "LOOP checkpoint" in str(err.value)
    assert not marker.exists()
    pickle.loads(files[1].read_bytes())  # the control: unpickled unsafely, the pickle does run
    assert marker.exists()


@pytest.mark.parametrize("content", [b"", b"\x00garbage\xff" * 50, None, "list"])
def test_non_checkpoints_fail_with_one_line(tmp_path, content):
    path = tmp_path / "x.ckpt"
    if content is None:
        pass  # missing file
    elif content == "list":
        torch.save([torch.zeros(2)], path)  # loadable safely, but not a LOOP checkpoint
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        read_checkpoint(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_what_loop_writes_loads_with_weights_only(training_toy, tmp_path):
    _train(training_toy, tmp_path, epochs=1)
    for name in ("last.ckpt", "best.ckpt"):
        ckpt = torch.load(tmp_path / name, map_location="cpu", weights_only=True)
        assert {"model", "meta", "state"} <= set(ckpt)
    model, wrapper, meta = load_model(tmp_path / "best.ckpt")
    assert meta["detector"]["name"] == NAME


def test_resume_from_a_crafted_last_ckpt_does_not_run_it(training_toy, tmp_path):
    files, marker = _crafted(tmp_path)
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.ckpt").write_bytes(files[0].read_bytes())
    with pytest.raises(CheckpointError):
        _train(training_toy, out, epochs=1, resume=True)
    assert not marker.exists()


def _cli_refuses_crafted(tmp_path, toy, commands):
    files, marker = _crafted(tmp_path)
    image = toy.image_path(toy.scenes[0].frames[0])
    args_of = {
        "predict": ["predict", f"checkpoint={files[0]}", f"images={image}", f"out={tmp_path}/p"],
        "eval": ["eval", f"checkpoint={files[1]}", f"dataset.root={toy.root}", "scenes=[toy_01]"],
        "export": ["export", f"checkpoint={files[0]}", f"out={tmp_path}/m.onnx"],
        "servo": ["servo", f"checkpoint={files[1]}", "scenes=1", f"out={tmp_path}/s"],
    }
    for command in commands:
        out = subprocess.run([str(LOOP), *args_of[command]], capture_output=True, text=True,
                             timeout=300, cwd=tmp_path)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr + out.stdout
        assert "not a LOOP checkpoint" in out.stderr
    assert not marker.exists()


def test_cli_predict_and_eval_refuse_a_crafted_checkpoint_without_traceback(tmp_path, training_toy):
    _cli_refuses_crafted(tmp_path, training_toy, ["predict", "eval"])


@pytest.mark.slow
def test_cli_export_and_servo_refuse_a_crafted_checkpoint_without_traceback(tmp_path, training_toy):
    """The same path as predict (``model_io.load_model``); slow: two more CLI start-ups."""
    _cli_refuses_crafted(tmp_path, training_toy, ["export", "servo"])


def test_cli_user_errors_of_train_and_predict_are_one_line(tmp_path, training_toy):
    """A FormatError (train on a latin-1 dataset.yaml) and a checkpoint whose detector is not
    installed here (predict) print one line and exit 2, with no traceback around them."""
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "dataset.yaml").write_bytes("name: caf\xe9\n".encode("latin-1"))
    # its detector is registered in this process only
    _train(training_toy, tmp_path / "m", epochs=1)
    image = training_toy.image_path(training_toy.scenes[0].frames[0])
    for args, message in ((["train", f"dataset.root={bad}", f"out={tmp_path}/r"], "UTF-8"),
                          (["predict", f"checkpoint={tmp_path}/m/last.ckpt",
                            f"images={image}", f"out={tmp_path}/p"], NAME)):
        out = subprocess.run([str(LOOP), *args], capture_output=True, text=True, timeout=300,
                             cwd=tmp_path)
        assert out.returncode == 2, out.stdout + out.stderr
        assert "Traceback" not in out.stderr + out.stdout and message in out.stderr
        assert len([ln for ln in out.stderr.splitlines() if ln.startswith("loop ")]) == 1


# -- wrong codec and wrapper options, another class table -----------------------------------------

@pytest.mark.parametrize("codec,wrapper", [({"angle_step": "abc"}, {}),
                                           ({"angle_step": 1e-3}, {}),
                                           ({"angle_step": 10}, {"no_such_option": 1})])
def test_bad_codec_and_wrapper_values_are_config_errors(training_toy, codec, wrapper):
    from loop_core.model_io import make_codec, make_wrapper

    with pytest.raises(ConfigError, match="codec|wrapper"):
        make_wrapper(training_toy.classes, make_codec(training_toy.classes, codec), wrapper)


def test_eval_refuses_a_checkpoint_of_another_class_table(training_toy, tmp_path):
    from loop_core.data.model import ClassInfo, Dataset
    from loop_core.model_io import check_class_table

    _, _, meta = _setup(training_toy)
    other = Dataset([ClassInfo("tile", 1.0), ClassInfo("plate", 2.0)], [], tmp_path)
    with pytest.raises(CheckpointError, match="plate.*tile"):
        check_class_table(meta, other, "m.ckpt")
    check_class_table(meta, training_toy, "m.ckpt")  # the same table passes


# -- a crafted pose entry names the checkpoint (issue 38, item 8) ---------------------------------

def _template(**change):
    """A template as a checkpoint holds it (tensors: ``weights_only`` loads no NumPy array)."""
    part = {"intensity": torch.zeros(3, 8, 16), "edges": torch.zeros(3, 8, 16),
            "w_intensity": torch.ones(8, 16), "w_edges": torch.ones(8, 16),
            "top_w": 12.0, "top_h": 6.0}
    return {k: v for k, v in {**part, **change}.items() if v is not None}


@pytest.mark.parametrize("pose,words", [
    ({"version": 1, "templates": [{"r": 1.0}, None]}, "lack intensity"),
    ({"version": 1, "templates": "rr"}, "not a list of one per class (2)"),
    ({"version": 1, "templates": [None]}, "hold 1 templates"),
    ({"version": 2, "templates": [None, None]}, "version 2"),
    ("pose", "str, not a mapping"),
    ({"version": 1, "templates": [_template(top_w=None), None]}, "lack top_w"),
    ({"version": 1, "templates": [_template(edges=torch.zeros(8, 16)), None]}, "shape"),
    ({"version": 1, "templates": [_template(intensity=torch.full((3, 8, 16), float("nan"))),
                                  None]}, "not finite"),
    ({"version": 1, "templates": [_template(top_h=-1.0), None]}, "top_h=-1.0"),
    ({"version": 1, "templates": [_template(top_h="wide"), None]}, "no number"),
    ({"version": 1, "templates": [_template(  # issue 38, item 4: 29 s a detection at 2000x2000
        intensity=torch.zeros(3, 8, 1537), edges=torch.zeros(3, 8, 1537),
        w_intensity=torch.ones(8, 1537), w_edges=torch.ones(8, 1537)), None]},
     "over the limit of 1536 px a side"),
])
def test_a_crafted_pose_entry_is_one_error_naming_the_checkpoint(training_toy, tmp_path, pose,
                                                                   words):
    """A checkpoint whose ``pose`` entry is not the templates ``loop train`` writes is a
    ``CheckpointError`` naming the file and the fix (a ``KeyError 'r'``, a ``ValueError`` or
    NaN scores before)."""
    def craft(ckpt):
        ckpt["pose"] = pose
    _assert_crafted_is_refused(training_toy, tmp_path, craft, "its pose templates ('pose') ", words)


@pytest.mark.parametrize("craft, words", [
    (lambda state: state["weights"].update({"out.weight": torch.zeros(2, 2)}),
     "holds weights that are not the box stage's network"),
    (lambda state: state.update(version=9), "has version 9, not 1"),
    (lambda state: state["weights"]["out.bias"].fill_(float("inf")), "holds weights that are not finite"),
])
def test_a_crafted_box_stage_is_one_error_naming_the_checkpoint(training_toy, tmp_path, craft,
                                                                words):
    from tests.box_stage.test_stage import random_stage

    def put(ckpt):
        ckpt["boxes"] = random_stage().state()
        craft(ckpt["boxes"])
    _assert_crafted_is_refused(training_toy, tmp_path, put, "its box stage ('boxes') ", words)


def _assert_crafted_is_refused(training_toy, tmp_path, craft, starts: str, words: str) -> None:
    """A trained checkpoint changed by ``craft(ckpt)`` fails to load with one line naming the
    file (then ``starts``), ``words`` and the fix."""
    _train(training_toy, tmp_path / "m", epochs=1)
    ckpt = torch.load(tmp_path / "m" / "last.ckpt", weights_only=True)
    craft(ckpt)
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    with pytest.raises(CheckpointError) as err:
        load_model(crafted)
    message = str(err.value)
    assert message.startswith(f"{crafted}: {starts}") and "\n" not in message
    assert words in message and "train the model again" in message, message


@pytest.mark.parametrize("modes,words", [
    ({"ratios": [[1.0]], "shares": [[1.0]]}, "shape modes of 1 classes for 2"),
    ({"ratios": [[1.0], [2.0, 3.0]], "shares": [[1.0], [0.7, 0.7]]}, "summing to 1"),
    ({"ratios": [[1.0], [2.0]]}, "expected"),
])
def test_crafted_shape_modes_are_one_error_naming_the_checkpoint(training_toy, tmp_path, modes,
                                                                  words):
    def craft(ckpt):
        ckpt["meta"]["shape_modes"] = modes
    _assert_crafted_is_refused(training_toy, tmp_path, craft, "its 'meta' has shape modes", words)
