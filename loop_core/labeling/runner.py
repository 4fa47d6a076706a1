"""Label videos to a native dataset: one video in this process, or a folder of videos with a
process pool that resumes after a kill without redoing finished videos.

Output folder ``out`` (a native dataset, ``loop_core.data.formats.native``)::

    dataset.yaml                               class table + the finished scenes
    scenes/<video>/images/000123.jpg           frames whose labels were trusted (video index)
    scenes/<video>/labels.jsonl                one line per such frame, frame 0 first
    labeling/<video>/quality.csv               one QualityRecord per frame, rejected ones too
    labeling/<video>/quality.png               the quality over the video
    labeling/<video>/previews/000100.jpg       every Nth frame with its boxes (or why rejected)
    labeling/<video>/summary.json              written last: the video's completion mark
    labeling/summary.json                      every video's summary and warnings

Rejected frames get no image and no label line in the dataset: a wrong label teaches a detector
more harm than a missing frame. Frames are copied as JPEG (the native layout), since a video's
frames cannot be referenced in place.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from loop_core.data.formats import native
from loop_core.kit.formats import folder_name_problem
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.io import atomic_open, atomic_write_json, atomic_write_text, remove_stale_temps
from loop_core.labeling import first_labels, quality, report
from loop_core.labeling.propagate import Options, Propagator
from loop_core.labeling.video_io import VideoSource, find_videos
from loop_core.processes import die_with_parent

REPORT_DIR = "labeling"
SUMMARY_FILE = "summary.json"


@dataclass
class LabelJob:
    """Everything one worker needs to label one video (picklable).

    :param options: keyword options of :func:`loop_core.labeling.propagate_with_quality`.
    :param preview_every: write a preview every this many frames (0 = none); rejected frames
        get one too (at most ``max_rejected_previews``).
    """

    video: VideoSource
    first: first_labels.FirstLabels
    classes: list[ClassInfo]
    out: Path
    options: dict = field(default_factory=dict)
    preview_every: int = 50
    max_rejected_previews: int = 20
    jpeg_quality: int = 95
    progress: bool = True
    position: int | None = None


def report_dir(out: Path, name: str) -> Path:
    return Path(out) / REPORT_DIR / name


def is_done(out: Path, name: str) -> bool:
    """A video is finished when its summary (written last, atomically) says so."""
    path = report_dir(out, name) / SUMMARY_FILE
    if not path.is_file():
        return False
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return False  # cut short or unreadable: not a completion mark, the video is redone
    return isinstance(summary, dict) and bool(summary.get("complete"))


def _frames_checked(job: LabelJob):
    """The video's frames; frame 0 must match the size the labels were made on."""
    names = job.video.frame_names()
    for i, frame in enumerate(job.video.frames()):
        if i == 0:
            if frame is None:
                raise ValueError(f"{job.video.path}: frame 0 ({names[0] if names else 'first'})"
                                 " cannot be decoded")
            h, w = frame.shape[:2]
            if (w, h) != (job.first.width, job.first.height):
                raise ValueError(
                    f"{job.video.path}: frame 0 is {w}x{h} but the first-frame labels "
                    f"({job.first.source}) were made on a {job.first.width}x{job.first.height} "
                    "image (fix: label frame 0 of this very video, at its resolution)")
        yield frame


def label_video(job: LabelJob) -> dict:
    """Label one video (see the module docstring for what is written); returns its summary."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    name = job.video.name
    scene_dir = Path(job.out) / "scenes" / name
    rep = report_dir(job.out, name)
    names = [c.name for c in job.classes]
    records: list[quality.QualityRecord] = []
    file_names = job.video.frame_names()
    n_rejected_previews = 0
    bar = tqdm(total=job.video.frame_count(), desc=name, unit="frame", disable=not job.progress,
               position=job.position, leave=job.position is None, dynamic_ncols=True)
    for stale in (scene_dir, rep):  # leftovers of a killed run of this very video
        if stale.exists():
            shutil.rmtree(stale)
    labels_file = Path(job.out) / native.labels_path(name)
    with atomic_open(labels_file, "w") as fh:
        for frame, boxes, rec in _track(job):
            bar.update(1)
            if boxes is None and frame is None and file_names and rec.index < len(file_names):
                rec.reason = f"{rec.reason} [{file_names[rec.index]}]"
            records.append(rec)
            if boxes is not None:
                rel = native.image_path(name, rec.index)
                report.write_jpeg(Path(job.out) / rel, frame, job.jpeg_quality)
                f = Frame(rel, frame.shape[1], frame.shape[0], boxes, job.first.cls,
                          _visibility(boxes, frame.shape))
                fh.write(json.dumps(native.frame_record(f, job.classes)) + "\n")
            want = bool(job.preview_every) and rec.index % job.preview_every == 0
            if (boxes is None and frame is not None
                    and n_rejected_previews < job.max_rejected_previews):
                want, n_rejected_previews = True, n_rejected_previews + 1
            if want and frame is not None:
                report.write_jpeg(rep / "previews" / f"{rec.index:06d}.jpg",
                                  report.preview(frame, boxes, job.first.cls, names, rec), 85)
    bar.close()
    atomic_write_text(rep / "quality.csv", quality.records_to_csv(records))
    report.plot_quality(records, rep / "quality.png", title=name)
    summary = quality.summarize(records)
    summary.update({"name": name, "video": str(job.video.path), "first": job.first.source,
                    "dataset_scene": str(scene_dir.relative_to(job.out)),
                    "wall_seconds": time.perf_counter() - t0, "complete": True})
    expected = job.video.frame_count()
    if expected and not job.video.is_folder and len(records) < 0.98 * expected:
        summary["warnings"].append(f"decoded {len(records)} frames of the {expected} the file "
                                   f"announces: the video may be truncated after frame "
                                   f"{len(records) - 1}")
    summary = _finite(summary)
    atomic_write_json(rep / SUMMARY_FILE, summary)  # the completion mark, written last
    return summary


def _finite(obj):
    """``obj`` with every NaN/infinite float replaced by ``None`` (strict JSON)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


def _track(job: LabelJob):
    """``(frame, boxes or None, QualityRecord)`` for every frame of the job's video."""
    opts, rules = Options.from_kwargs(**job.options)
    frames = _frames_checked(job)
    first = next(frames)
    tracker = Propagator(first, job.first.obb, job.first.cls, opts, rules)
    yield first, tracker.obb0.copy(), tracker.first_record
    for frame in frames:
        boxes, rec = tracker.step(frame)
        yield frame, boxes, rec


def _visibility(boxes: np.ndarray, shape) -> np.ndarray:
    """Fraction of each box's corners inside the frame (0, 0.25, .. 1): a cheap proxy of the
    visible fraction of the part, enough for ``Frame.visible(threshold)`` filtering."""
    from loop_core.geometry import obb_to_corners

    c = obb_to_corners(boxes)
    h, w = shape[:2]
    inside = (c[..., 0] >= 0) & (c[..., 0] <= w) & (c[..., 1] >= 0) & (c[..., 1] <= h)
    return inside.mean(axis=1)


#: Each pool worker ends when the labelling process that started it dies, ``kill -9`` included
#: (a worker left behind would go on writing the dataset).
_die_with_parent = die_with_parent


def _init_pool(lock, parent_pid: int | None = None) -> None:
    from tqdm import tqdm

    if parent_pid is not None:
        _die_with_parent(parent_pid)
    tqdm.set_lock(lock)  # the workers' frame bars share the terminal without tearing


def _worker(job: LabelJob) -> dict:
    import cv2

    cv2.setNumThreads(1)
    identity = mp.current_process()._identity
    if job.progress and job.position is None and identity:
        job.position = int(identity[0])  # one bar line per pool worker, under the videos bar
    from loop_core.errors import DiskFullError

    try:
        return label_video(job)
    except DiskFullError:  # no room for any video: the run stops, saying which file and why
        raise
    except Exception as exc:  # one bad video must not stop the others; reported by the parent
        return {"name": job.video.name, "video": str(job.video.path), "complete": False,
                "error": f"{type(exc).__name__}: {exc}"}


def complete_summaries(out: Path) -> list[dict]:
    """The summaries of every finished video under ``out`` (sorted by name)."""
    found = []
    for rep in sorted((Path(out) / REPORT_DIR).glob(f"*/{SUMMARY_FILE}")):
        try:
            summary = json.loads(rep.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, OSError):
            continue  # not a completion mark
        if isinstance(summary, dict) and summary.get("complete"):
            found.append(summary)
    return found


def write_dataset_meta(out: Path, classes: list[ClassInfo], name: str) -> Path:
    """``dataset.yaml`` listing every finished scene under ``out`` (rebuilt after each video)."""
    scenes = []
    for summary in complete_summaries(out):
        scenes.append(Scene(summary["name"], [], {"source": summary["video"],
                                                  "labelled_from": summary["first"],
                                                  "accepted_fraction":
                                                      round(summary["accepted_fraction"], 4)}))
    return native.write_meta(Dataset(classes, scenes, Path(out), name), out)


def label_all(video: str | Path, first: str | Path, out: str | Path, *,
              first_format: str | None = None, classes=None, workers: int | None = None,
              options: dict | None = None, preview_every: int = 50, jpeg_quality: int = 95,
              progress: bool = True, force: bool = False, name: str | None = None,
              corrections: str | Path | None = None) -> dict:
    """Label a video, an image folder, or every video/image folder inside a folder.

    :param first: the frame-0 labels (a dataset in any supported format, see ``first_labels``).
    :param workers: processes for a folder of videos (default: one per CPU, at most one per
        video); 1 runs in this process.
    :param force: redo videos already finished (default: skip them, so a killed run resumes).
    :param corrections: a person's corrected frames, CVAT for images 1.1 (an XML, or a folder of
        ``<video>.xml``), put in place of the propagated labels after labelling
        (:func:`loop_core.labeling.review.apply_corrections`); every labelled or corrected video
        gets ``labeling/<video>/review.xml`` to correct in CVAT.
    :returns: ``{"videos": [summaries], "skipped": [...], "failed": [...], "warnings": [...],
        "corrections": {video: {"corrected": [...], ...}}}``.
    """
    from loop_core.labeling.review import REVIEW_FILE, apply_corrections, write_review

    out = Path(out)
    videos = find_videos(video)
    for v in videos:  # a video's name becomes a folder under out/scenes and out/labeling
        problem = folder_name_problem(v.name)
        if problem:
            raise ValueError(f"{v.path}: video {problem}, so it cannot name a scene folder "
                             "(fix: rename the file or folder)")
    labels = first_labels.load_dataset(first, first_format, classes)
    firsts = first_labels.pick(labels, [v.name for v in videos])
    check_class_table(out, list(labels.classes))
    done = [v.name for v in videos if not force and is_done(out, v.name)]
    pending = [v for v in videos if v.name not in done]
    dataset_name = name or out.name
    # Kill safety: from here on, dataset.yaml lists only videos whose completion mark exists.
    # A video about to be (re)labelled loses its mark first, and dataset.yaml is rewritten
    # without it, before its folder is touched; it is listed again once its mark is written.
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)
    remove_stale_temps(out / REPORT_DIR)
    for v in pending:
        mark = report_dir(out, v.name) / SUMMARY_FILE
        if mark.exists():
            mark.unlink()
    write_dataset_meta(out, list(labels.classes), dataset_name)
    opts = dict(options or {})
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(pending) or 1))
    jobs = [LabelJob(v, firsts[v.name], list(labels.classes), out, opts, preview_every,
                     jpeg_quality=jpeg_quality, progress=progress) for v in pending]
    results = []

    def finished(res: dict) -> None:
        results.append(res)
        if res.get("complete"):  # list it now: a kill later keeps what is done
            write_dataset_meta(out, list(labels.classes), dataset_name)

    if n_workers == 1:
        for j in jobs:
            finished(_worker(j))
    else:
        from tqdm import tqdm

        ctx = mp.get_context("spawn")  # no fork of a process holding OpenCV's thread pool
        lock = ctx.RLock()
        tqdm.set_lock(lock)
        with ctx.Pool(n_workers, initializer=_init_pool, initargs=(lock, os.getpid())) as pool:
            for res in tqdm(pool.imap_unordered(_worker, jobs), total=len(jobs), desc="videos",
                            unit="video", disable=not progress, position=0):
                finished(res)
    write_dataset_meta(out, list(labels.classes), dataset_name)
    now = sorted((r for r in results if r.get("complete")), key=lambda r: r["name"])
    failed = [r for r in results if not r.get("complete")]
    corrected = apply_corrections(out, corrections) if corrections else {}
    for video in sorted({r["name"] for r in now} | set(corrected) | set(done)):
        if video in corrected or video not in done or \
                not (report_dir(out, video) / REVIEW_FILE).is_file():
            write_review(out, video)
    overall = {
        "out": str(out), "videos": now, "skipped": done, "failed": failed,
        "warnings": first_labels.class_table_warnings(first, labels, first_format, classes)
                    + [f"{r['name']}: {w}" for r in now for w in r["warnings"]]
                    + [f"{r['name']}: FAILED {r['error']}" for r in failed],
        "corrections": corrected,
    }
    # the file covers the whole output: the videos skipped as finished keep their summaries
    on_disk = {**overall, "videos": complete_summaries(out),
               "labelled_this_run": [r["name"] for r in now]}
    atomic_write_json(out / REPORT_DIR / SUMMARY_FILE, on_disk)
    return overall


def check_class_table(out: Path, classes: list[ClassInfo]) -> None:
    """Refuse to add videos to ``out`` when its ``dataset.yaml`` has another class table: the
    scenes already there were labelled against it, and one table must describe them all."""
    from loop_core.data.errors import FormatError
    from loop_core.kit.formats import class_row, item_lines, load_yaml, parse_class_list

    path = Path(out) / native.META_FILE
    if not path.is_file():
        return
    meta, node = load_yaml(path)
    if not isinstance(meta, dict) or meta.get("format") != native.FORMAT_NAME:
        raise FormatError(path, None, "this is not a LOOP dataset.yaml",
                          "label into a new out= folder")
    theirs = parse_class_list(meta.get("classes"), path, item_lines(node, "classes"))
    if [class_row(c) for c in theirs] != [class_row(c) for c in classes]:
        def show(table):
            return ", ".join(f"{c.name} (ratio {c.ratio:g}, symmetry {c.symmetry})" for c in table)

        raise FormatError(path, None, f"the dataset's class table [{show(theirs)}] differs from "
                          f"the first labels' [{show(classes)}]",
                          "label into a new out= folder, or use the class table of this dataset "
                          "(classes=...)")
