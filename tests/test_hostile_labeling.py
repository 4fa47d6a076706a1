"""Issue 17, item 4: a `loop label` killed at any write leaves a readable dataset and resumes; a
forced relabel never lists a half-written scene; another class table is refused; the summary
keeps skipped videos; pool workers die with a killed parent."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

sys.path.insert(0, str(Path(__file__).resolve().parent))

from procs import children, kill_all, wait_gone  # noqa: E402

from loop_core import io as loop_io  # noqa: E402
from loop_core.data.errors import FormatError  # noqa: E402
from loop_core.data.formats import native  # noqa: E402
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene  # noqa: E402
from loop_core.labeling import runner  # noqa: E402
from loop_core.labeling.synthetic import CameraPath, photo_table, warped_video  # noqa: E402

CLASSES = [ClassInfo("glue", 2.0), ClassInfo("clip", 1.5, symmetry=2)]
OPTIONS = {"nfeatures": 500}


@pytest.fixture(scope="module")
def clip():
    """3 small frames: every write of a run is killed once, so runs must be cheap."""
    return list(warped_video(CameraPath(frames=3, turn=0.1, scale_end=0.95), (320, 240),
                             table=photo_table(800)))


@pytest.fixture(scope="module")
def big_clip():
    return list(warped_video(CameraPath(frames=4, turn=0.1, scale_end=0.95), table=photo_table()))


def _first_labels(root: Path, names, clip, classes=CLASSES) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    image, obb = clip[0]
    h, w = image.shape[:2]
    scenes = []
    for name in names:
        cv2.imwrite(str(root / f"{name}_000.jpg"), image)
        scenes.append(Scene(name, [Frame(f"{name}_000.jpg", w, h, obb, np.arange(len(obb)) % 2)]))
    native.write_dataset(Dataset(classes, scenes, root))
    return root


def _videos(root: Path, names, clip) -> Path:
    for name in names:
        (root / name).mkdir(parents=True)
        for i, (frame, _) in enumerate(clip):
            cv2.imwrite(str(root / name / f"frame_{i}.png"), frame)
    return root


@pytest.fixture
def cheap_plots(monkeypatch):
    """The quality plot as a one-line atomic write (same place in the write order, no
    matplotlib), so that killing a run at each of its writes stays quick."""
    monkeypatch.setattr(runner.report, "plot_quality",
                        lambda records, path, title="": loop_io.atomic_write_text(path, title))


class _Killed(BaseException):
    """A kill: not an Exception, so the runner's per-video error handler does not catch it."""


def _label(videos, first, out, **kw):
    return runner.label_all(videos, first, out, workers=1, progress=False, preview_every=0,
                            options=OPTIONS, **kw)


def _killed_at(monkeypatch, n: int, call) -> bool:
    """Run ``call`` with the n-th atomic rename raising :class:`_Killed`; True if it was."""
    real = loop_io._commit
    count = {"n": 0}

    def commit(tmp, path):
        count["n"] += 1
        if count["n"] == n:
            raise _Killed()
        real(tmp, path)

    monkeypatch.setattr(loop_io, "_commit", commit)
    try:
        call()
        return False
    except _Killed:
        return True
    finally:
        monkeypatch.setattr(loop_io, "_commit", real)


def _readable(out: Path) -> list[str]:
    """The scenes of the dataset on disk (it must read, images included), [] if none yet."""
    if not (out / native.META_FILE).exists():
        return []
    ds = native.read_dataset(out)
    for s in ds.scenes:
        assert len(s.frames) > 0, s.name
    return [s.name for s in ds.scenes]


def _shape(out: Path) -> dict:
    ds = native.read_dataset(out)
    return {s.name: [f.image for f in s.frames] for s in ds.scenes}


def test_a_kill_at_every_write_leaves_a_readable_dataset_that_resumes(tmp_path, clip,
                                                                      monkeypatch, cheap_plots):
    names = ["v1", "v2"]
    videos = _videos(tmp_path / "videos", names, clip)
    first = _first_labels(tmp_path / "first", names, clip)
    _label(videos, first, tmp_path / "clean")
    clean = _shape(tmp_path / "clean")
    n = 0
    while True:
        n += 1
        out = tmp_path / f"kill_{n}"
        if not _killed_at(monkeypatch, n, lambda: _label(videos, first, out)):
            break
        listed = _readable(out)
        assert set(listed) <= set(names)
        _label(videos, first, out)  # the rerun completes what the kill left
        assert _shape(out) == clean, n
        summary = json.loads((out / "labeling" / "summary.json").read_text())
        assert sorted(v["name"] for v in summary["videos"]) == names  # skipped ones kept
    assert n > 10


def test_a_killed_forced_relabel_never_lists_a_half_written_scene(tmp_path, clip, monkeypatch,
                                                                  cheap_plots):
    names = ["v1"]
    videos = _videos(tmp_path / "videos", names, clip)
    first = _first_labels(tmp_path / "first", names, clip)
    _label(videos, first, tmp_path / "clean")
    clean = _shape(tmp_path / "clean")
    n = 0
    while True:
        n += 1
        out = tmp_path / f"force_{n}"
        _label(videos, first, out)
        if not _killed_at(monkeypatch, n, lambda: _label(videos, first, out, force=True)):
            break
        _readable(out)  # raises if dataset.yaml lists a scene whose folder is gone or partial
        _label(videos, first, out)
        assert _shape(out) == clean, n
    assert n > 5


def test_temporaries_of_a_kill_9_are_removed_by_the_rerun(tmp_path, clip):
    names = ["v1"]
    videos = _videos(tmp_path / "videos", names, clip)
    first = _first_labels(tmp_path / "first", names, clip)
    out = tmp_path / "out"
    (out / "labeling").mkdir(parents=True)
    stale = [out / ".dataset.yaml.k9xyz.tmp", out / "labeling" / ".summary.json.k9xyz.tmp"]
    for p in stale:
        p.write_text("half")
    _label(videos, first, out)
    assert not any(p.exists() for p in stale)


def test_another_class_table_is_refused_and_nothing_changes(tmp_path, clip):
    names = ["v1"]
    videos = _videos(tmp_path / "videos", names, clip)
    first = _first_labels(tmp_path / "first", names, clip)
    out = tmp_path / "out"
    _label(videos, first, out)
    before = (out / "dataset.yaml").read_text()
    other = _first_labels(tmp_path / "other", names, clip,
                          [ClassInfo("glue", 2.0), ClassInfo("clip", 1.5, symmetry=4)])
    for force in (False, True):
        with pytest.raises(FormatError, match="class table") as err:
            _label(videos, other, out, force=force)
        assert "symmetry 4" in str(err.value) and "symmetry 2" in str(err.value)
        assert (out / "dataset.yaml").read_text() == before
    assert _shape(out)


def test_resumed_summary_keeps_the_skipped_videos(tmp_path, clip):
    names = ["v1", "v2"]
    videos = _videos(tmp_path / "videos", names, clip)
    first = _first_labels(tmp_path / "first", names, clip)
    out = tmp_path / "out"
    _label(videos, first, out)
    (out / "labeling" / "v2" / "summary.json").unlink()
    res = _label(videos, first, out)
    assert res["skipped"] == ["v1"]
    summary = json.loads((out / "labeling" / "summary.json").read_text())
    assert [v["name"] for v in summary["videos"]] == names
    assert summary["labelled_this_run"] == ["v2"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_pool_workers_die_with_a_killed_parent(tmp_path, big_clip):
    long_clip = big_clip * 60  # 240 frames a video: far longer than the 3 s the test waits
    names = ["v1", "v2"]
    videos = _videos(tmp_path / "videos", names, long_clip)
    first = _first_labels(tmp_path / "first", names, big_clip)
    script = (f"from loop_core.labeling import runner\n"
              f"runner.label_all({str(videos)!r}, {str(first)!r}, {str(tmp_path / 'out')!r}, "
              f"workers=2, progress=False, preview_every=0, options={OPTIONS!r})\n")
    env = dict(os.environ, MPLBACKEND="Agg")
    parent = subprocess.Popen([sys.executable, "-c", script], env=env)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            # the pool's workers (the resource tracker is a child too, so wait for 3)
            workers = children(parent.pid)
            if len(workers) >= 3 and any((tmp_path / "out" / "scenes").glob("*/images/*.jpg")):
                break
            time.sleep(0.2)
        assert len(workers) >= 3, workers
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        left = wait_gone(workers, 3)
        assert not left, f"workers outlived their killed parent: {left}"
    finally:
        if parent.poll() is None:
            parent.kill()
        kill_all(workers)


def test_a_video_whose_name_is_no_folder_name_is_refused(tmp_path, clip):
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "..mp4").write_bytes(b"x")  # its stem is "."
    (tmp_path / "out" / "scenes" / "keep").mkdir(parents=True)
    first = _first_labels(tmp_path / "first", ["v1"], clip)
    with pytest.raises(ValueError, match="folder"):
        _label(videos / "..mp4", first, tmp_path / "out")
    assert (tmp_path / "out" / "scenes" / "keep").is_dir()


@pytest.mark.parametrize("content", ["[1]", '{"complete": tr', "null", b"\xff\xfe"])
def test_a_truncated_or_mistyped_completion_mark_means_not_done(tmp_path, content):
    """A video's ``summary.json`` cut short or not an object is no completion mark: the video
    is labelled again (a JSON list was an ``AttributeError`` traceback)."""
    mark = tmp_path / runner.REPORT_DIR / "v1" / runner.SUMMARY_FILE
    mark.parent.mkdir(parents=True)
    mark.write_bytes(content if isinstance(content, bytes) else content.encode())
    assert runner.is_done(tmp_path, "v1") is False
    assert runner.complete_summaries(tmp_path) == []
