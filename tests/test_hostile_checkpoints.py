"""Issue 17, items 1, 5, 6, 7: crafted checkpoints never run, a resume keeps the best checkpoint
and refuses another model, a kill at any checkpoint write resumes, wrong configs are one clear
error, files honour the umask."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent / "fixture_plugin"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from toydata import fcos_tiny_setup, make_toy_dataset, register_fcos_tiny  # noqa: E402

from loop_core import io as loop_io  # noqa: E402
from loop_core.errors import CheckpointError, ConfigError, UserError  # noqa: E402
from loop_core.model_io import load_model, read_checkpoint  # noqa: E402
from loop_core.train import TrainConfig, TrainState, _save, fit  # noqa: E402

NAME = "fcos_tiny_hostile"
LOOP = Path(sys.executable).parent / "loop"


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_fcos_tiny(NAME)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("toy"), frames=4)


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


# -- item 1: no file that LOOP reads runs code ------------------------------------------------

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


def test_what_loop_writes_loads_with_weights_only(toy, tmp_path):
    _train(toy, tmp_path, epochs=1)
    for name in ("last.ckpt", "best.ckpt"):
        ckpt = torch.load(tmp_path / name, map_location="cpu", weights_only=True)
        assert {"model", "meta", "state"} <= set(ckpt)
    model, wrapper, meta = load_model(tmp_path / "best.ckpt")
    assert meta["detector"]["name"] == NAME


def test_resume_from_a_crafted_last_ckpt_does_not_run_it(toy, tmp_path):
    files, marker = _crafted(tmp_path)
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.ckpt").write_bytes(files[0].read_bytes())
    with pytest.raises(CheckpointError):
        _train(toy, out, epochs=1, resume=True)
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


def test_cli_predict_and_eval_refuse_a_crafted_checkpoint_without_traceback(tmp_path, toy):
    _cli_refuses_crafted(tmp_path, toy, ["predict", "eval"])


@pytest.mark.slow
def test_cli_export_and_servo_refuse_a_crafted_checkpoint_without_traceback(tmp_path, toy):
    """The same path as predict (``model_io.load_model``); slow: two more CLI start-ups."""
    _cli_refuses_crafted(tmp_path, toy, ["export", "servo"])


def test_cli_user_errors_of_train_and_predict_are_one_line(tmp_path, toy):
    """A FormatError (train on a latin-1 dataset.yaml) and a checkpoint whose detector is not
    installed here (predict) print one line and exit 2, with no traceback around them."""
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "dataset.yaml").write_bytes("name: caf\xe9\n".encode("latin-1"))
    _train(toy, tmp_path / "m", epochs=1)  # its detector is registered in this process only
    image = toy.image_path(toy.scenes[0].frames[0])
    for args, message in ((["train", f"dataset.root={bad}", f"out={tmp_path}/r"], "UTF-8"),
                          (["predict", f"checkpoint={tmp_path}/m/last.ckpt",
                            f"images={image}", f"out={tmp_path}/p"], NAME)):
        out = subprocess.run([str(LOOP), *args], capture_output=True, text=True, timeout=300,
                             cwd=tmp_path)
        assert out.returncode == 2, out.stdout + out.stderr
        assert "Traceback" not in out.stderr + out.stdout and message in out.stderr
        assert len([ln for ln in out.stderr.splitlines() if ln.startswith("loop ")]) == 1


def test_a_file_that_is_no_video_is_a_user_error(tmp_path):
    from loop_core.commands.predict import frames_of

    not_video = tmp_path / "notes.mp4"
    not_video.write_bytes(b"hello")
    with pytest.raises(UserError, match="notes.mp4"):
        list(frames_of(not_video))


# -- item 5: resume keeps the best, refuses another model, survives a kill at any write -----

class _Model(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(2))


def test_resume_never_overwrites_a_better_best_ckpt(tmp_path):
    model = _Model()
    opt = torch.optim.Adam(model.parameters())
    meta = {"detector": {"name": "m"}, "codec": {}, "classes": []}
    state = TrainState(epoch=1, history=[{"epoch": 1, "val_mAP": 0.8}])
    _save(tmp_path, model, opt, state, meta, 0.8)
    # a resumed run starts from last.ckpt's state, as fit() does
    resumed = TrainState(**read_checkpoint(tmp_path / "last.ckpt")["state"])
    assert resumed.best_map == pytest.approx(0.8)
    resumed.epoch = 2
    resumed.history.append({"epoch": 2, "val_mAP": 0.5})
    _save(tmp_path, model, opt, resumed, meta, 0.5)
    best = read_checkpoint(tmp_path / "best.ckpt")["state"]
    assert best["epoch"] == 1 and best["best_map"] == pytest.approx(0.8)


def test_resume_with_another_angle_step_or_class_table_is_refused(toy, tmp_path):
    _train(toy, tmp_path, epochs=1, step=30.0)
    with pytest.raises(CheckpointError, match="codec"):
        _train(toy, tmp_path, epochs=2, resume=True, step=45.0)


def test_temporaries_of_a_kill_9_are_removed_by_the_resume(toy, tmp_path):
    """A real ``kill -9`` runs no clean-up, so atomic_open's temporary stays: the resume drops it."""
    _train(toy, tmp_path, epochs=1)
    stale = [tmp_path / ".last.ckpt.k9xyz.tmp", tmp_path / ".best.ckpt.k9xyz.tmp"]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    keep = tmp_path / "notes.tmp"
    keep.write_text("not LOOP's")
    _train(toy, tmp_path, epochs=2, resume=True)
    assert not any(p.exists() for p in stale) and keep.exists()


class _Killed(BaseException):
    """A kill: not an Exception, so no handler of LOOP's swallows it."""


def test_a_kill_at_every_checkpoint_write_resumes(toy, tmp_path, monkeypatch):
    clean = _train(toy, tmp_path / "clean", epochs=2)
    real = loop_io._commit
    n = 0
    while True:
        n += 1
        out = tmp_path / f"kill_{n}"
        calls = {"n": 0}

        def commit(tmp, path, calls=calls, limit=n):
            calls["n"] += 1
            if calls["n"] == limit:
                raise _Killed()
            real(tmp, path)

        monkeypatch.setattr(loop_io, "_commit", commit)
        try:
            _train(toy, out, epochs=2)
            killed = False
        except _Killed:
            killed = True
        monkeypatch.setattr(loop_io, "_commit", real)
        if not killed:
            break  # n is past the last write of a whole run
        for name in ("last.ckpt", "best.ckpt"):  # whatever is on disk is whole
            if (out / name).exists():
                read_checkpoint(out / name)
        state = _train(toy, out, epochs=2, resume=True)
        assert state.epoch == 2
        assert not list(out.glob(".*.tmp")), "a temporary file survived the resume"
        best = read_checkpoint(out / "best.ckpt")["state"]
        assert best["best_map"] == pytest.approx(clean.best_map)
    assert n > 4  # every write of the run was killed once


# -- item 6: wrong configs are one clear error ------------------------------------------------

@pytest.mark.parametrize("key,value", [("epochs", "abc"), ("epochs", -1), ("epochs", 0),
                                       ("batch_size", 2.5), ("lr", 0), ("val_fraction", 1.5),
                                       ("lr_schedule", "linear"), ("epochs", True)])
def test_bad_train_values_are_config_errors(key, value):
    with pytest.raises(ConfigError, match=f"train.{key}"):
        TrainConfig.from_mapping({key: value})


@pytest.mark.parametrize("value", ["abc", pytest.param("-1", marks=pytest.mark.slow)])
def test_cli_train_bad_epochs_is_one_line_and_nonzero(tmp_path, toy, value):
    out = subprocess.run([str(LOOP), "train", f"dataset.root={toy.root}",
                          f"train.epochs={value}", f"out={tmp_path}/run"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and "train.epochs" in out.stderr
    assert not (tmp_path / "run" / "done.json").exists()


@pytest.mark.parametrize("codec,wrapper", [({"angle_step": "abc"}, {}),
                                           ({"angle_step": 1e-3}, {}),
                                           ({"angle_step": 10}, {"no_such_option": 1})])
def test_bad_codec_and_wrapper_values_are_config_errors(toy, codec, wrapper):
    from loop_core.model_io import make_codec, make_wrapper

    with pytest.raises(ConfigError, match="codec|wrapper"):
        make_wrapper(toy.classes, make_codec(toy.classes, codec), wrapper)


def test_eval_refuses_a_checkpoint_of_another_class_table(toy, tmp_path):
    from loop_core.data.model import ClassInfo, Dataset
    from loop_core.model_io import check_class_table

    _, _, meta = _setup(toy)
    other = Dataset([ClassInfo("tile", 1.0), ClassInfo("plate", 2.0)], [], tmp_path)
    with pytest.raises(CheckpointError, match="plate.*tile"):
        check_class_table(meta, other, "m.ckpt")
    check_class_table(meta, toy, "m.ckpt")  # the same table passes


def test_user_errors_are_one_class():
    from loop_core.data.errors import FormatError
    from loop_core.labeling.video_io import VideoError

    assert issubclass(FormatError, UserError) and issubclass(VideoError, UserError)
    assert issubclass(CheckpointError, ValueError)


# -- issue 38, item 8: a crafted pose entry names the checkpoint ------------------------------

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
def test_a_crafted_pose_entry_is_one_error_naming_the_checkpoint(toy, tmp_path, pose, words):
    """A checkpoint whose ``pose`` entry is not the templates ``loop train`` writes is a
    ``CheckpointError`` naming the file and the fix (a ``KeyError 'r'``, a ``ValueError`` or
    NaN scores before)."""
    _train(toy, tmp_path / "m", epochs=1)
    ckpt = torch.load(tmp_path / "m" / "last.ckpt", weights_only=True)
    ckpt["pose"] = pose
    crafted = tmp_path / "crafted.ckpt"
    torch.save(ckpt, crafted)
    with pytest.raises(CheckpointError) as err:
        load_model(crafted)
    message = str(err.value)
    assert message.startswith(f"{crafted}: its pose templates ('pose') ") and "\n" not in message
    assert words in message and "train the model again" in message, message


# -- item 7: files honour the umask -----------------------------------------------------------

def test_atomic_files_honour_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        loop_io.atomic_write_text(tmp_path / "a.txt", "x")
        loop_io.atomic_save_torch({"a": torch.zeros(1)}, tmp_path / "b.ckpt")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
        assert (tmp_path / "b.ckpt").stat().st_mode & 0o777 == 0o644
        os.umask(0o027)
        loop_io.atomic_write_bytes(tmp_path / "c.bin", b"x")
        assert (tmp_path / "c.bin").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)
    assert loop_io.current_umask() == old


def test_a_written_dataset_is_world_readable_under_umask_022(tmp_path):
    old = os.umask(0o022)
    try:
        ds = make_toy_dataset(tmp_path, scenes=1, frames=1)
    finally:
        os.umask(old)
    for p in [tmp_path / "dataset.yaml", ds.root / "scenes" / "toy_00" / "labels.jsonl"]:
        assert p.stat().st_mode & 0o777 == 0o644, p
    assert np.all([p.stat().st_mode & 0o004 for p in tmp_path.rglob("*") if p.is_file()])
