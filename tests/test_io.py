"""loop_core.io: a write that finds no room (a full disk, a quota, ``ulimit -f``) is one error
naming the file and the fix, in the library and in ``loop label/train/predict`` (issue 38, item
8); LOOP's own JSON records that are cut short name their file (``io.read_record``); atomic
writes honour the umask (issue 17, item 7)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from loop_core import io as loop_io
from loop_core.errors import RecordError, UserError
from loop_core.io import read_record
from loop_core.kit.testing import make_toy_dataset
from tests import FIXTURE_PLUGIN, ROOT

sys.path.insert(0, str(FIXTURE_PLUGIN))
NAME = "fcos_tiny_io"

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="resource.RLIMIT_FSIZE (POSIX)")


def _limited(script: str, limit: int, cwd: Path) -> subprocess.CompletedProcess:
    """``script`` in a fresh Python whose files may grow to ``limit`` bytes (``ulimit -f``:
    a write beyond fails with ``EFBIG``, Python ignores ``SIGXFSZ``)."""
    head = ("import resource, sys\n"
            f"sys.path[:0] = [{str(ROOT)!r}, {str(FIXTURE_PLUGIN)!r}]\n"
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n")
    return subprocess.run([sys.executable, "-c", head + script], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def test_a_write_without_room_names_the_file_and_keeps_the_old_one(tmp_path):
    old = tmp_path / "m" / "last.ckpt"
    old.parent.mkdir()
    old.write_bytes(b"the old checkpoint")
    run = _limited(
        "import json, torch\n"
        "from loop_core import io\n"
        "from loop_core.errors import DiskFullError, UserError\n"
        "said = {}\n"
        f"for name, write in [('torch', lambda: io.atomic_save_torch(torch.zeros(100000), {str(old)!r})),\n"
        f"                    ('text', lambda: io.atomic_write_text({str(old)!r}, 'x' * 100000))]:\n"
        "    try:\n"
        "        write()\n"
        "    except DiskFullError as exc:\n"
        "        said[name] = [str(exc), isinstance(exc, (UserError, OSError))]\n"
        "print(json.dumps(said))\n", 50_000, tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    said = json.loads(run.stdout)
    assert sorted(said) == ["text", "torch"]  # torch.save's RuntimeError too
    for message, is_user_error in said.values():
        assert is_user_error and "\n" not in message
        assert message.startswith(f"{old}: no room to write it ([Errno 27] File too large")
        assert f"df -h {old.parent}" in message and "ulimit -f" in message
    assert old.read_bytes() == b"the old checkpoint"
    assert [p.name for p in old.parent.iterdir()] == ["last.ckpt"]  # no temporary file left


def _one_line(run: subprocess.CompletedProcess, command: str, where: Path) -> str:
    said = run.stdout + run.stderr
    assert run.returncode == 2, said[-3000:]
    assert "Traceback" not in said, said[-3000:]
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith(f"loop {command}: ")]
    assert len(lines) == 1, said[-3000:]
    assert lines[0].startswith(f"loop {command}: {where}") and "no room to write" in lines[0]
    assert "then run the command again" in lines[0]
    return lines[0]


def _main(*args: str) -> str:
    return f"from loop_core.cli import main\nsys.exit(main({list(args)!r}))\n"


QUIET = ["progress=false", "hydra.output_subdir=null", "hydra/job_logging=disabled"]


def test_loop_train_on_a_full_disk_is_one_line(tmp_path):
    make_toy_dataset(tmp_path / "toy", scenes=2, frames=4, layout="pair")
    out = tmp_path / "run"
    run = _limited(_main("train", f"dataset.root={tmp_path / 'toy'}", "detector=yolov3_tiny",
                         "detector.input_size=128", "train=smoke", "train.epochs=1",
                         "codec.angle_step=30", f"out={out}", f"runs_dir={tmp_path / 'runs'}",
                         *QUIET), 1_000_000, tmp_path)  # the first checkpoint is larger
    line = _one_line(run, "train", out)
    assert ".ckpt: no room" in line
    assert not list(out.glob(".*.tmp")) and not (out / "done.json").exists()


def test_loop_predict_on_a_full_disk_is_one_line(tmp_path):
    import torch
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny
    from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny

    from loop_core.io import atomic_save_torch

    toy = make_toy_dataset(tmp_path / "toy", scenes=1, frames=3, layout="pair", train_scenes=0)
    register_fcos_tiny(NAME)
    codec, _, meta = fcos_tiny_setup(toy, NAME)
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.ckpt"
    atomic_save_torch({"meta": meta, "model": build_fcos_tiny(codec.num_expanded, CONFIG)
                       .state_dict()}, ckpt)
    out = tmp_path / "pred"
    run = _limited(f"from tests.fcos_tiny import register_fcos_tiny\nregister_fcos_tiny({NAME!r})\n"
                   + _main("predict", f"checkpoint={ckpt}", f"images={toy.image_path(toy.scenes[0].frames[0]).parent}",
                           f"out={out}", f"runs_dir={tmp_path / 'runs'}", *QUIET),
                   1500, tmp_path)
    _one_line(run, "predict", out)
    assert not list(out.rglob(".*.tmp"))


def test_loop_label_on_a_full_disk_is_one_line(tmp_path):
    """The labelling pool's worker stops the run on it (not a failed video among others)."""
    from tests.labelled_videos import first_labels, video_folders

    from loop_core.labeling.synthetic import CameraPath, photo_table, warped_video

    clip = list(warped_video(CameraPath(frames=3, turn=0.1, scale_end=0.95), (320, 240),
                             table=photo_table(800)))
    videos = video_folders(tmp_path / "videos", ["v1", "v2"], clip)
    first = first_labels(tmp_path / "first", ["v1", "v2"], clip)
    out = tmp_path / "out"
    run = _limited(_main("label", f"video={videos}", f"first={first}", f"out={out}",
                         "workers=2", "preview_every=0", "propagate.nfeatures=500",
                         f"runs_dir={tmp_path / 'runs'}", *QUIET), 4000, tmp_path)
    _one_line(run, "label", out)
    # the other worker, stopped with the pool, may leave a temporary file (the next run removes
    # it); what is on disk under its final name reads
    from loop_core.data.formats import native

    assert [s.name for s in native.read_dataset(out).scenes] == []  # no video was finished


@pytest.mark.parametrize("content,why", [('{"a": [1, 2', "truncated JSON"),
                                         ('{"a": 1,, }', "not JSON"),
                                         ("3", "a JSON int, not the object"),
                                         (b"\xff{}", "not UTF-8")])
def test_a_record_cut_short_or_mistyped_names_its_file_and_the_fix(tmp_path, content, why):
    path = tmp_path / "record.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(RecordError) as err:
        read_record(path, "remove it")
    assert isinstance(err.value, UserError)
    assert str(err.value).startswith(f"{path}: {why}") and str(err.value).endswith(": remove it")
    path.write_text('{"a": 1}')
    assert read_record(path, "remove it") == {"a": 1}


# -- files honour the umask -----------------------------------------------------------------------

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
        ds = make_toy_dataset(tmp_path, scenes=1, frames=1, layout="pair", train_scenes=0)
    finally:
        os.umask(old)
    for p in [tmp_path / "dataset.yaml", ds.root / "scenes" / "toy_00" / "labels.jsonl"]:
        assert p.stat().st_mode & 0o777 == 0o644, p
    assert np.all([p.stat().st_mode & 0o004 for p in tmp_path.rglob("*") if p.is_file()])
