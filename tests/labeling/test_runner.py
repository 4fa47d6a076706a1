"""`loop label` end to end (loop_core.labeling.runner): video file / image folder / folder of
videos in, native dataset, quality CSV, plot, previews and summary out; clear errors; the review
loop through CVAT; a run killed at any write leaves a readable dataset and resumes, a forced
relabel never lists a half-written scene, another class table is refused, the summary keeps
skipped videos, pool workers die with a killed parent."""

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

from tests.kills import killed_at  # noqa: E402
from tests.labelled_videos import CLASSES, first_labels, video_folders  # noqa: E402
from tests.procs import children, kill_all, wait_gone  # noqa: E402

from loop_core import io as loop_io  # noqa: E402
from loop_core.data.errors import FormatError  # noqa: E402
from loop_core.data.formats import native  # noqa: E402
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene  # noqa: E402
from loop_core.geometry import iou_pairs  # noqa: E402
from loop_core.labeling import runner  # noqa: E402
from loop_core.labeling.synthetic import CameraPath, photo_table, warped_video  # noqa: E402
from loop_core.labeling.video_io import VideoError, VideoSource, find_videos  # noqa: E402

OPTIONS = {"nfeatures": 500}


@pytest.fixture(scope="module")
def clip():
    """24 frames at 640x480 with exact ground truth."""
    return list(warped_video(CameraPath(frames=24, turn=0.6, scale_end=0.85), table=photo_table()))


def _first_labels(root: Path, scenes: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """A native dataset holding frame 0 (image and labels) of each named video."""
    root.mkdir(parents=True, exist_ok=True)
    sc = []
    for name, (image, obb) in scenes.items():
        cv2.imwrite(str(root / f"{name}_000.jpg"), image)
        h, w = image.shape[:2]
        sc.append(Scene(name, [Frame(f"{name}_000.jpg", w, h, obb, np.arange(len(obb)) % 2)]))
    native.write_dataset(Dataset(CLASSES, sc, root))
    return root


def _write_video(path: Path, frames) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (640, 480))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def _write_folder(path: Path, frames) -> Path:
    path.mkdir(parents=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(path / f"frame_{i}.png"), f)
    return path


def test_label_a_video_file(tmp_path, clip):
    frames = [f for f, _ in clip]
    frames[8] = np.zeros_like(frames[8])
    video = _write_video(tmp_path / "scene_a.avi", frames)
    first = _first_labels(tmp_path / "first", {"scene_a": clip[0]})
    out = tmp_path / "out"
    res = runner.label_all(video, first, out, preview_every=10, progress=False)
    assert [v["name"] for v in res["videos"]] == ["scene_a"] and not res["failed"]
    ds = native.read_dataset(out)
    assert ds.class_names == ["glue", "clip"]
    scene = ds.scene("scene_a")
    idx = [int(Path(f.image).stem) for f in scene.frames]
    assert idx == [i for i in range(24) if i != 8]           # the black frame left out
    for f, i in zip(scene.frames, idx):
        assert iou_pairs(f.obb, clip[i][1]).min() > 0.85     # MJPG-compressed frames
        assert list(f.cls) == [0, 1, 0, 1, 0]
    rep = out / "labeling" / "scene_a"
    csv_lines = (rep / "quality.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 25 and "rejected,black" in csv_lines[9]
    assert (rep / "quality.png").read_bytes()[:4] == b"\x89PNG"
    previews = sorted(p.name for p in (rep / "previews").iterdir())
    assert previews == ["000000.jpg", "000008.jpg", "000010.jpg", "000020.jpg"]
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["complete"] and summary["rejected"] == 1
    assert summary["rejection_reasons"] == {"black": 1}


def test_image_folder_with_a_corrupt_file(tmp_path, clip):
    folder = _write_folder(tmp_path / "scene_b", [f for f, _ in clip[:10]])
    (folder / "frame_5.png").write_bytes(b"not a png")
    first = _first_labels(tmp_path / "first", {"scene_b": clip[0]})
    res = runner.label_all(folder, first, tmp_path / "out", progress=False, preview_every=0)
    s = res["videos"][0]
    assert s["frames"] == 10 and s["rejected"] == 1
    rows = (tmp_path / "out/labeling/scene_b/quality.csv").read_text().splitlines()
    assert "frame 5" in rows[6] and "frame_5.png" in rows[6]


def test_unreadable_video_is_a_clear_error(tmp_path, clip):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(VideoError, match="broken.mp4"):
        next(VideoSource.of(bad).frames())
    with pytest.raises(VideoError, match="no such file"):
        find_videos(tmp_path / "missing")
    first = _first_labels(tmp_path / "first", {"broken": clip[0]})
    res = runner.label_all(bad, first, tmp_path / "out", progress=False)
    assert res["failed"] and "broken.mp4" in res["failed"][0]["error"]


def test_first_labels_must_match_the_video(tmp_path, clip):
    folder = _write_folder(tmp_path / "scene_c", [f for f, _ in clip[:3]])
    first = _first_labels(tmp_path / "first", {"other": clip[0], "more": clip[0]})
    with pytest.raises(ValueError, match="no first-frame labels for video"):
        runner.label_all(folder, first, tmp_path / "out", progress=False)
    small = _write_folder(tmp_path / "tiny", [cv2.resize(f, (320, 240)) for f, _ in clip[:3]])
    first = _first_labels(tmp_path / "first2", {"tiny": clip[0]})
    res = runner.label_all(small, first, tmp_path / "out2", progress=False)
    assert "320x240" in res["failed"][0]["error"]


def test_folder_of_videos_resumes_without_redoing_finished_ones(tmp_path, clip):
    root = tmp_path / "videos"
    root.mkdir()
    frames = [f for f, _ in clip[:4]]
    names = ["v1", "v2", "v3"]
    for n in names:
        _write_folder(root / n, frames)
    first = _first_labels(tmp_path / "first", {n: clip[0] for n in names})
    out = tmp_path / "out"
    res = runner.label_all(root, first, out, workers=2, progress=False, preview_every=0)
    assert sorted(v["name"] for v in res["videos"]) == names
    assert [s.name for s in native.read_dataset(out).scenes] == names
    # simulate a kill while v2 was being written: labels there, no completion mark, a stray
    # image of the killed run
    (out / "labeling/v2/summary.json").unlink()
    (out / "scenes/v2/images/000099.jpg").write_bytes(b"partial")
    stamp = (out / "labeling/v1/summary.json").stat().st_mtime_ns
    res = runner.label_all(root, first, out, workers=1, progress=False, preview_every=0)
    assert res["skipped"] == ["v1", "v3"]
    assert [v["name"] for v in res["videos"]] == ["v2"]
    assert (out / "labeling/v1/summary.json").stat().st_mtime_ns == stamp
    assert not (out / "scenes/v2/images/000099.jpg").exists()
    assert len(list((out / "scenes/v2/images").iterdir())) == 4
    assert [s.name for s in native.read_dataset(out).scenes] == names
    res = runner.label_all(root, first, out, workers=1, progress=False, force=True,
                           preview_every=0)
    assert len(res["videos"]) == 3 and res["skipped"] == []


@pytest.mark.slow
def test_loop_label_console_script(tmp_path, clip):
    folder = _write_folder(tmp_path / "scene_d", [f for f, _ in clip[:6]])
    first = _first_labels(tmp_path / "first", {"scene_d": clip[0]})
    loop = Path(sys.executable).with_name("loop")
    env = dict(os.environ, MPLBACKEND="Agg")
    cmd = [str(loop), "label", f"video={folder}", f"first={first}", f"out={tmp_path / 'out'}",
           "progress=false", "propagate.nfeatures=800", f"runs_dir={tmp_path / 'runs'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "scene_d" in proc.stdout and "100.0%" in proc.stdout
    assert (tmp_path / "out" / "dataset.yaml").is_file()


def test_loop_label_command(tmp_path, clip, compose, capsys):
    from loop_core.commands import label

    first = _first_labels(tmp_path / "first", {"scene_e": clip[0]})
    folder = _write_folder(tmp_path / "scene_e", [f for f, _ in clip[:3]])
    cfg = compose("label", [f"video={folder}", f"first={first}", f"out={tmp_path / 'ok'}",
                            "progress=false", "propagate.nfeatures=500"])
    assert label.main(cfg) == 0
    printed = capsys.readouterr().out
    assert "scene_e" in printed and "100.0%" in printed
    assert native.read_dataset(tmp_path / "ok").scene("scene_e").frames
    cfg = compose("label", [f"video={tmp_path / 'nothing'}", f"first={first}",
                            f"out={tmp_path / 'out'}", "progress=false"])
    assert label.main(cfg) == 2
    assert "no such file" in capsys.readouterr().out
    cfg = compose("label", [f"video={folder}", f"first={tmp_path / 'nolabels'}",
                            f"out={tmp_path / 'out'}", "progress=false"])
    assert label.main(cfg) == 2
    assert "nolabels" in capsys.readouterr().out


def test_the_review_loop_out_to_cvat_and_corrected_frames_back(tmp_path, clip, compose, capsys):
    """``loop label`` writes each video's review.xml (CVAT for images 1.1, images by file name);
    a person moves a box in one frame, deletes boxes in another and exports the task; ``loop label
    corrections=`` puts exactly those two frames in the dataset, again after ``force=true``."""
    from loop_core.commands import label as command
    from loop_core.data.formats import cvat
    from loop_core.data.errors import FormatError
    from loop_core.labeling.review import CORRECTIONS_FILE, REVIEW_FILE

    frames = [f for f, _ in clip]
    video = _write_video(tmp_path / "scene_a.avi", frames)
    first = _first_labels(tmp_path / "first", {"scene_a": clip[0]})
    out = tmp_path / "out"
    base = [f"video={video}", f"first={first}", f"out={out}", "progress=false",
            "preview_every=0", "workers=1"]
    assert command.main(compose("label", base)) == 0
    review = out / "labeling" / "scene_a" / REVIEW_FILE
    before = native.read_dataset(out)
    exported = cvat.read(review, check_images=False)  # what CVAT is given, as it reads it
    labelled = before.scenes[0].frames
    assert [Path(f.image).name for f in exported.scenes[0].frames] == \
        [Path(f.image).name for f in labelled]
    for a, b in zip(exported.scenes[0].frames, labelled):
        np.testing.assert_allclose(a.obb, b.obb, atol=1e-3)
    # the person's corrections: frame 5's first box moved 6 px, frame 9's boxes but the first deleted
    xml = review.read_text()
    names = [Path(f.image).name for f in labelled]
    fixed = cvat.read(review, check_images=False)
    f5, f9 = fixed.scenes[0].frames[5], fixed.scenes[0].frames[9]
    f5.obb[0, 0] += 6.0
    f9.obb, f9.cls, f9.visibility = f9.obb[:1], f9.cls[:1], f9.visibility[:1]
    xml = cvat.document(fixed, [names], scene_folders=False)
    (tmp_path / "fixed").mkdir()
    (tmp_path / "fixed" / "scene_a.xml").write_text(xml)
    assert command.main(compose("label", [*base, f"corrections={tmp_path / 'fixed'}"])) == 0
    said = capsys.readouterr().out
    assert "corrections of scene_a" in said and "2 frames replaced" in said
    after = native.read_dataset(out).scenes[0].frames
    assert after[5].obb[0, 0] == pytest.approx(labelled[5].obb[0, 0] + 6.0, abs=1e-3)
    assert len(after[9]) == 1 and len(labelled[9]) > 1
    for k in set(range(len(after))) - {5, 9}:
        np.testing.assert_array_equal(after[k].obb, labelled[k].obb)
    record = json.loads((out / "labeling" / "scene_a" / CORRECTIONS_FILE).read_text())
    assert record["corrected"] == sorted([names[5], names[9]])
    assert record["unchanged"] == len(after) - 2
    assert "6" in review.read_text() and cvat.read(review, check_images=False).scenes[0] \
        .frames[9].obb.shape == (1, 5)  # review.xml now shows the corrected labels
    # a relabelling from scratch keeps the person's corrections
    assert command.main(compose("label", [*base, "force=true",
                                          f"corrections={tmp_path / 'fixed'}"])) == 0
    again = native.read_dataset(out).scenes[0].frames
    assert again[5].obb[0, 0] == pytest.approx(after[5].obb[0, 0], abs=1e-3) and len(again[9]) == 1
    # a label the dataset does not have: one line that names the file
    (tmp_path / "fixed" / "scene_a.xml").write_text(xml.replace("glue", "hammer"))
    assert command.main(compose("label", [*base, f"corrections={tmp_path / 'fixed'}"])) == 2
    assert "scene_a.xml" in capsys.readouterr().out
    with pytest.raises(FormatError, match="no <video>.xml"):
        from loop_core.labeling.review import apply_corrections
        apply_corrections(out, tmp_path)


# -- a kill at any write, a forced relabel, another class table, a killed parent ------------------

@pytest.fixture(scope="module")
def small_clip():
    """3 small frames: every write of a run is killed once, so runs must be cheap."""
    return list(warped_video(CameraPath(frames=3, turn=0.1, scale_end=0.95), (320, 240),
                             table=photo_table(800)))


@pytest.fixture(scope="module")
def big_clip():
    return list(warped_video(CameraPath(frames=4, turn=0.1, scale_end=0.95), table=photo_table()))


@pytest.fixture
def cheap_plots(monkeypatch):
    """The quality plot as a one-line atomic write (same place in the write order, no
    matplotlib), so that killing a run at each of its writes stays quick."""
    monkeypatch.setattr(runner.report, "plot_quality",
                        lambda records, path, title="": loop_io.atomic_write_text(path, title))


def _label(videos, first, out, **kw):
    return runner.label_all(videos, first, out, workers=1, progress=False, preview_every=0,
                            options=OPTIONS, **kw)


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


def _labelled_once(tmp_path: Path, names: list, clip) -> tuple:
    """``(videos, first labels, the labelled dataset's shape)`` of a clean, uninterrupted run."""
    videos = video_folders(tmp_path / "videos", names, clip)
    first = first_labels(tmp_path / "first", names, clip)
    _label(videos, first, tmp_path / "clean")
    return videos, first, _shape(tmp_path / "clean")


def test_a_kill_at_every_write_leaves_a_readable_dataset_that_resumes(tmp_path, small_clip,
                                                                      monkeypatch, cheap_plots):
    names = ["v1", "v2"]
    videos, first, clean = _labelled_once(tmp_path, names, small_clip)
    n = 0
    while True:
        n += 1
        out = tmp_path / f"kill_{n}"
        if not killed_at(monkeypatch, n, lambda: _label(videos, first, out)):
            break
        listed = _readable(out)
        assert set(listed) <= set(names)
        _label(videos, first, out)  # the rerun completes what the kill left
        assert _shape(out) == clean, n
        summary = json.loads((out / "labeling" / "summary.json").read_text())
        assert sorted(v["name"] for v in summary["videos"]) == names  # skipped ones kept
    assert n > 10


def test_a_killed_forced_relabel_never_lists_a_half_written_scene(tmp_path, small_clip, monkeypatch,
                                                                  cheap_plots):
    names = ["v1"]
    videos, first, clean = _labelled_once(tmp_path, names, small_clip)
    n = 0
    while True:
        n += 1
        out = tmp_path / f"force_{n}"
        _label(videos, first, out)
        if not killed_at(monkeypatch, n, lambda: _label(videos, first, out, force=True)):
            break
        _readable(out)  # raises if dataset.yaml lists a scene whose folder is gone or partial
        _label(videos, first, out)
        assert _shape(out) == clean, n
    assert n > 5


def test_temporaries_of_a_kill_9_are_removed_by_the_rerun(tmp_path, small_clip):
    names = ["v1"]
    videos = video_folders(tmp_path / "videos", names, small_clip)
    first = first_labels(tmp_path / "first", names, small_clip)
    out = tmp_path / "out"
    (out / "labeling").mkdir(parents=True)
    stale = [out / ".dataset.yaml.k9xyz.tmp", out / "labeling" / ".summary.json.k9xyz.tmp"]
    for p in stale:
        p.write_text("half")
    _label(videos, first, out)
    assert not any(p.exists() for p in stale)


def test_another_class_table_is_refused_and_nothing_changes(tmp_path, small_clip):
    names = ["v1"]
    videos = video_folders(tmp_path / "videos", names, small_clip)
    first = first_labels(tmp_path / "first", names, small_clip)
    out = tmp_path / "out"
    _label(videos, first, out)
    before = (out / "dataset.yaml").read_text()
    other = first_labels(tmp_path / "other", names, small_clip,
                          [ClassInfo("glue", 2.0), ClassInfo("clip", 1.5, symmetry=4)])
    for force in (False, True):
        with pytest.raises(FormatError, match="class table") as err:
            _label(videos, other, out, force=force)
        assert "symmetry 4" in str(err.value) and "symmetry 2" in str(err.value)
        assert (out / "dataset.yaml").read_text() == before
    assert _shape(out)


def test_resumed_summary_keeps_the_skipped_videos(tmp_path, small_clip):
    names = ["v1", "v2"]
    videos = video_folders(tmp_path / "videos", names, small_clip)
    first = first_labels(tmp_path / "first", names, small_clip)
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
    videos = video_folders(tmp_path / "videos", names, long_clip)
    first = first_labels(tmp_path / "first", names, big_clip)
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


def test_a_video_whose_name_is_no_folder_name_is_refused(tmp_path, small_clip):
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "..mp4").write_bytes(b"x")  # its stem is "."
    (tmp_path / "out" / "scenes" / "keep").mkdir(parents=True)
    first = first_labels(tmp_path / "first", ["v1"], small_clip)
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
