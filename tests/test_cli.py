"""The `loop` console script and what its commands share (loop_core.cli, loop_core.commands): the
commands and their help, Hydra's flags anywhere, the common options (progress=false reaching
what draws the bars), dataset.root, user errors as one line."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from loop_core import commands
from loop_core.cli import main
from loop_core.errors import CheckpointError, UserError

LOOP = Path(sys.executable).parent / "loop"


def test_help_lists_exactly_the_commands_that_exist(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.split("commands:", 1)[1].splitlines()
              if line.startswith("  ")]
    assert listed == list(commands.available())
    assert "plugins" in listed and "train" in listed


def test_unknown_command_exits_2(capsys):
    assert main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err


def test_unknown_detector_exits_nonzero_and_names_the_available_ones():
    out = subprocess.run([str(LOOP), "train", "detector=no_such_detector"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "unknown detector 'no_such_detector'" in out.stderr
    assert "Available detectors:" in out.stderr
    assert "loop.plugins" in out.stderr  # says how a plugin is installed


def test_plugins_command_runs():
    out = subprocess.run([str(LOOP), "plugins"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


# -- Hydra's flags anywhere among the overrides (issue 21) -----------------------------------

def test_hydra_flags_are_taken_anywhere_among_the_overrides():
    from loop_core.cli import split_hydra_args

    flags, overrides = split_hydra_args(["a=1", "-m", "b=2,3", "--cfg", "job", "c=[1,2]",
                                         "--info", "x=1", "--info", "defaults", "--resolve"])
    assert flags == ["-m", "--cfg", "job", "--info", "--info", "defaults", "--resolve"]
    assert overrides == ["a=1", "b=2,3", "c=[1,2]", "x=1"]
    assert split_hydra_args(["--cfg=job", "-p", "detector", "d=4"]) == (
        ["--cfg=job", "-p", "detector"], ["d=4"])


def test_sweep_keys_tell_swept_keys_from_the_others():
    from loop_core.cli import sweep_keys

    swept, others = sweep_keys(["a=1", "b=2,3", "+c=x", "rerun=[loop_10@ssdlite]", "d=range(1,3)"])
    assert swept == ["b", "d"] and others == ["a", "c", "rerun"]


def _loop(*args, timeout=120):
    return subprocess.run([str(LOOP), *args], capture_output=True, text=True, timeout=timeout)


def test_cfg_job_after_an_override_prints_the_composed_config():
    out = _loop("compare", "detector=ssdlite", "--cfg", "job")  # the failing example
    assert out.returncode == 0, out.stderr
    assert "ssdlite320_mobilenet_v3_large" in out.stdout and "unrecognized" not in out.stderr
    out = _loop("train", "--cfg", "job", "codec.angle_step=20", "-p", "codec")
    assert out.returncode == 0, out.stderr
    assert "angle_step: 20" in out.stdout and "detector" not in out.stdout


def test_info_after_an_override():
    out = _loop("compare", "experiment=smoke", "--info", "defaults")
    assert out.returncode == 0, out.stderr
    assert "experiment/smoke" in out.stdout


def test_multirun_flag_after_an_override_runs_every_job(tmp_path):
    # `loop plugins` is the cheapest command; the sweep must give two jobs, not an argparse error
    out = _loop("plugins", f"runs_dir={tmp_path}", "-m", "seed=0,1")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("yolov3") >= 2 and "unrecognized arguments" not in out.stderr


# -- each command's own --help, and the options of every command (issue 20, points 4 and 7) ---

def test_command_help_shows_its_own_options_first():
    out = _loop("label", "video=x", "--help")  # --help anywhere, overrides or not
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("loop label: ")
    own = out.stdout.index("options of `loop label`")
    assert out.stdout.index("video:") > own and out.stdout.index("propagate:") > own
    assert out.stdout.index("options of every command") > out.stdout.index("propagate:")
    assert "synth:" not in out.stdout and "lift_cycles" not in out.stdout  # not the generator's
    assert "progress:" in out.stdout.split("options of every command", 1)[1]
    groups = out.stdout.split("config groups", 1)[1]
    assert "dataset" in groups and "demo, paper, tiny" in groups


def test_train_help_lists_its_groups_with_the_plugins_detectors():
    out = _loop("train", "--help")
    assert out.returncode == 0, out.stderr
    groups = out.stdout.split("config groups", 1)[1]
    detector = next(line for line in groups.splitlines() if line.strip().startswith("detector"))
    assert "default yolov3_tiny" in detector and "ssdlite" in detector and "yolov3" in detector
    assert "resume:" in out.stdout.split("options of every command")[0]
    # the chosen groups' own options, with their values and comments: what a user sets most
    keys = out.stdout.split("options of the chosen groups", 1)[1]
    assert "dataset.root: data/demo" in keys and "train.epochs: auto" in keys
    assert "train.augment.*" in keys and "detector.variant: tiny" in keys
    threshold = next(line for line in keys.splitlines() if "train.threshold:" in line)
    assert "#" in threshold  # its one-line comment from conf/train/auto.yaml
    # ... as the command line chooses them
    ssd = _loop("train", "detector=ssd", "train.epochs=7", "--help")
    assert ssd.returncode == 0, ssd.stderr
    assert "detector.variant: ssd300_vgg16" in ssd.stdout and "train.epochs: 7" in ssd.stdout


def test_every_command_has_the_common_options():
    from loop_core.cli import COMMON_OPTIONS
    from loop_core.config import compose

    for name in commands.available():
        cfg = compose(name, ["progress=false"])
        for option in COMMON_OPTIONS:
            assert option in cfg, (name, option)
        assert cfg.progress is False, name


def test_progress_is_accepted_by_predict_and_plus_progress_is_refused():
    out = _loop("predict", "progress=false", "--cfg", "job")
    assert out.returncode == 0, out.stderr
    assert "progress: false" in out.stdout
    for command in ("predict", "train"):
        out = _loop(command, "+progress=false")
        assert out.returncode == 2
        assert "write progress=false (without the +)" in out.stderr


class _Drawn(Exception):
    """What a spy raises in place of the work that would draw a command's bars."""


#: command -> (its overrides, ``module:function`` that draws its bars: told ``progress`` or, for
#: tqdm itself, ``disable``); {toy} is a toy dataset, {tmp} a folder with one image
DRAWS_BARS = {
    "calibrate": (["images={tmp}", "table_image={tmp}/im.jpg"],
                  "loop_core.cell.calibration:calibrate"),
    "compare": (["out={tmp}/compare"], "loop_core.synth.generate:generate"),
    "eval": (["dataset.root={toy}", "method=sift"], "loop_core.methods:evaluate_scenes"),
    "label": (["video={tmp}", "first={toy}", "out={tmp}/label"],
              "loop_core.labeling.runner:label_all"),
    "predict": (["checkpoint={tmp}/x.ckpt", "images={tmp}", "out={tmp}/predict",
                 "list_images=false"], "tqdm.auto:tqdm"),
    "servo": (["scenes=1", "out={tmp}/servo"], "loop_core.servo.run:run_cell"),
    "synth": (["out={tmp}/synth"], "loop_core.synth.generate:generate"),
    "train": (["dataset.root={toy}", "out={tmp}/train"], "loop_core.train:train_model"),
}
NO_BARS = {"export", "plugins", "serve"}


def test_every_command_is_known_to_draw_bars_or_not():
    assert set(DRAWS_BARS) | NO_BARS == set(commands.available())


@pytest.mark.parametrize("command", sorted(DRAWS_BARS))
def test_progress_false_reaches_what_draws_the_bars(command, toy, tmp_path, compose, monkeypatch):
    """`progress=false` is never ignored: each command that draws bars (tqdm, or a helper's
    progress argument) hands it on (the work itself is a spy here: nothing runs)."""
    from loop_core import methods

    overrides, target = DRAWS_BARS[command]
    module, function = target.split(":")
    cv2.imwrite(str(tmp_path / "im.jpg"), np.full((48, 64, 3), 120, np.uint8))
    told = []

    def spy(*args, **kwargs):
        told.append(not kwargs["disable"] if "disable" in kwargs else kwargs["progress"])
        raise _Drawn

    monkeypatch.setattr(importlib.import_module(module), function, spy)
    meta = {"classes": [{"name": "part", "ratio": 1.0}]}
    monkeypatch.setattr(methods, "loop_predictor", lambda *a, **k: (lambda images: [], meta))
    monkeypatch.setattr(methods, "baseline_predictor", lambda *a, **k: lambda images: [])
    cfg = compose(command, [o.format(toy=toy.root, tmp=tmp_path) for o in overrides]
                  + ["progress=false"])
    with pytest.raises(_Drawn):
        commands.load(command).main(cfg)
    assert told == [False]


def test_unknown_detector_in_a_detectors_list_is_named():
    out = _loop("compare", "detectors=[yolov3_tiny,no_such_detector]")
    assert out.returncode == 2
    assert "unknown detector 'no_such_detector'" in out.stderr


def test_predict_checks_images_first_with_one_line(tmp_path, capsys):
    """`images=` is checked before the model is loaded or `out` made: a camera names
    `loop serve source=`, a missing path or a folder without images names what images= takes;
    one line, exit status 2, no traceback (the checkpoint does not exist: it is never read)."""
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    cases = {"0": "loop serve checkpoint=... source=0",
             "/dev/video0": "source=/dev/video0",
             "rtsp://cam/1": "source=rtsp://cam/1",
             str(tmp_path / "missing.mp4"): "no such file or folder",
             str(empty): "a folder without images"}
    for images, fix in cases.items():
        code = main(["predict", f"images={images}", f"checkpoint={tmp_path / 'none.ckpt'}",
                     f"out={out}", f"runs_dir={tmp_path / 'runs'}"])
        err = capsys.readouterr()
        assert code == 2, (images, err)
        lines = [ln for ln in err.err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"loop predict: images={images}"), lines
        assert fix in lines[0] and "Traceback" not in err.err + err.out
        assert "none.ckpt" not in err.err and "device" not in err.out  # no model loaded
        assert not out.exists()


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


def test_user_errors_are_one_class():
    from loop_core.data.errors import FormatError
    from loop_core.labeling.video_io import VideoError

    assert issubclass(FormatError, UserError) and issubclass(VideoError, UserError)
    assert issubclass(CheckpointError, ValueError)
