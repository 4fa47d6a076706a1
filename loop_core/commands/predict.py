"""``loop predict``: oriented predictions (native-format lines) and rendered images.

The default ``score_threshold: auto`` is the threshold that maximised the F-score on the
validation frames when the checkpoint was written (``loop train`` stores it in the checkpoint's
meta, ``score_threshold``); a checkpoint without it (written before, or whose validation found
no part right) keeps every prediction the wrapper gives (its own floor, ``wrapper.score_threshold``), the ones ``loop eval`` scores.
Each image's count of parts is printed, then a summary (also ``out/summary.json``), and a hint
when most detections sit under a threshold that was not chosen on validation (a given one).
"""

from __future__ import annotations

from loop_core.cell.records import frame_record

HELP = "predict oriented boxes on images or a video with a trained model, and render them"

#: ``score_threshold`` of a checkpoint that stores none: keep what the wrapper keeps (as ``loop eval``)
FALLBACK_THRESHOLD = 0.0


def frames_of(path):
    """``(name, BGR image)`` pairs of an image file, an image folder or a video."""
    from pathlib import Path

    from loop_core.data.formats._common import read_color_image
    from loop_core.labeling.video_io import IMAGE_EXTENSIONS, VideoSource, image_files

    path = Path(path)
    if path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS:
        image = read_color_image(path)  # over MAX_IMAGE_PIXELS: a FormatError
        if image is None:
            raise SystemExit(f"{path}: not a readable image")
        yield path.name, image
        return
    source = VideoSource.of(path)
    names = [p.name for p in image_files(path)] if source.is_folder else None
    for i, frame in enumerate(source.frames()):
        name = names[i] if names else f"{i:06d}.jpg"
        if frame is None:
            print(f"warning: frame {i} ({name}) of {path} is unreadable; skipped")
            continue
        yield name, frame


def check_images(value) -> None:
    """Refuse an ``images=`` value that ``loop predict`` cannot read, before the model is loaded
    or ``out`` made: a :class:`~loop_core.errors.ConfigError` naming the value and the fix. A
    camera (``0``, ``/dev/video0``, ``rtsp://...``) is ``loop serve``'s ``source=``; a path that
    does not exist, or a folder without images, names what ``images=`` takes."""
    import stat
    from pathlib import Path

    from loop_core.errors import ConfigError
    from loop_core.labeling.video_io import IMAGE_EXTENSIONS, is_image_folder

    takes = "an image file, a folder of images or a video file"
    text = str(value).strip()
    path = Path(text)
    camera = (isinstance(value, int) or text.isdigit() or "://" in text
              or text.startswith("/dev/video"))
    if not camera and path.exists() and not path.is_dir() and not path.is_file():
        camera = stat.S_ISCHR(path.stat().st_mode)  # a device node
    if camera:
        raise ConfigError(f"images={text} is a camera or stream: `loop predict` reads {takes}; "
                          f"for a live camera run `loop serve checkpoint=... source={text}` "
                          f"(docs/cell.md), or record a video and pass images=VIDEO")
    if not text or not path.exists():
        raise ConfigError(f"images={text}: no such file or folder (fix: pass images= {takes})")
    if path.is_dir() and not is_image_folder(path):
        raise ConfigError(f"images={text}: a folder without images ({', '.join(IMAGE_EXTENSIONS)}"
                          f"); pass images= {takes} (one video at a time)")


def resolve_threshold(value, meta: dict) -> tuple[float, str]:
    """``(threshold, where it comes from)`` for the ``score_threshold`` option (a number or
    ``auto``: the checkpoint's validation threshold, else :data:`FALLBACK_THRESHOLD`)."""
    if value is None or str(value).strip().lower() == "auto":
        stored = meta.get("score_threshold") or {}
        if "value" in stored:
            where = ("the validation frames' parts moved onto tables the model never saw"
                     if stored.get("source") == "other tables" else "the validation frames")
            how = (f"auto: it maximised the F-score ({stored.get('fscore', float('nan')):.3f}) on "
                   f"{where} at epoch {stored.get('epoch', '?')} of training")
            return float(stored["value"]), how
        return FALLBACK_THRESHOLD, ("auto: this checkpoint stores no validation threshold (it "
                                    "predates them, or its validation found no part right), so "
                                    "every prediction the wrapper keeps is written, as `loop eval` "
                                    "scores them")
    try:
        threshold = float(value)
    except (TypeError, ValueError):
        raise SystemExit(f"score_threshold={value!r} is neither a number nor `auto`") from None
    if not 0.0 <= threshold <= 1.0:
        raise SystemExit(f"score_threshold={threshold:g} is outside [0, 1] (scores are in [0, 1])")
    return threshold, "given"


class Tally:
    """Counts over a prediction run: per image, per class, and the scores under the threshold."""

    def __init__(self, names: list[str], threshold: float):
        self.names, self.threshold = names, threshold
        self.images = 0
        self.kept: list[int] = []
        self.per_class = {n: 0 for n in names}
        self.under_scores: list[float] = []
        self.kept_scores: list[float] = []

    def add(self, cls, score, keep) -> None:
        self.images += 1
        self.kept.append(int(keep.sum()))
        for c in cls[keep].tolist():
            self.per_class[self.names[c]] += 1
        self.kept_scores += score[keep].tolist()
        self.under_scores += score[~keep].tolist()

    def summary(self) -> dict:
        import numpy as np

        kept = np.asarray(self.kept or [0])
        total = len(self.kept_scores) + len(self.under_scores)
        return {
            "images": self.images, "parts": int(kept.sum()) if self.kept else 0,
            "parts_per_image": {"mean": round(float(kept.mean()), 3), "min": int(kept.min()),
                                "max": int(kept.max())},
            "per_class": dict(self.per_class),
            "score_threshold": self.threshold,
            "detections": total, "under_threshold": len(self.under_scores),
            "median_score": round(float(np.median(self.kept_scores + self.under_scores)), 4)
            if total else None,
        }

    def hint(self, stored: float | None = None) -> str | None:
        """A hint when most detections scored under the threshold (the threshold hides them);
        ``stored``: the checkpoint's validation threshold, proposed when it is lower."""
        import numpy as np

        total = len(self.kept_scores) + len(self.under_scores)
        if not total or len(self.under_scores) <= 0.5 * total:
            return None
        median = float(np.median(self.under_scores))
        if stored is not None and stored < self.threshold:
            proposal = f"score_threshold=auto ({stored:g}, the best on this model's validation frames)"
        else:
            proposal = f"score_threshold={max(0.01, np.floor(100 * median) / 100):g}"
        return (f"hint: {len(self.under_scores)} of {total} detections "
                f"({100 * len(self.under_scores) / total:.0f}%) scored under "
                f"score_threshold={self.threshold:g} and were left out (their median score is "
                f"{median:.2f}); a short-trained model scores right detections low: try "
                f"{proposal}, check with `loop eval`, or train longer")


def image_line(name: str, cls, keep, names: list[str]) -> str:
    """``000012.jpg: 3 parts (glue 2, clip 1); 4 under the threshold``."""
    from collections import Counter

    kept = Counter(names[c] for c in cls[keep].tolist())
    n = sum(kept.values())
    line = f"{name}: {n} part{'s' if n != 1 else ''}"
    if kept:
        line += " (" + ", ".join(f"{k} {v}" for k, v in sorted(kept.items())) + ")"
    under = int((~keep).sum())
    return line + (f"; {under} under the threshold" if under else "")


def refine_only_output(predictor, threshold: float) -> None:
    """Let the model's box and pose stages refine only the detections that can be output: their
    ``min_score`` raised to ``threshold``. The box stage moves each box on its own, so what is
    written is the same. The poses written are the same (the pose stage never
    raises a score, and its suppression removes only lower-scoring detections: tests/pose/test_pose.py);
    detections under the threshold go unrefined, so a few that the stage would have dropped are
    counted in the summary's detections under the threshold, and none of them takes the place
    of a part that is written (``wrapper.pose.place_iou``: only fitted detections compete)."""
    from dataclasses import replace

    refiner = getattr(predictor, "pose_refiner", None)
    if refiner is not None and threshold > refiner.config.min_score:
        refiner.config = replace(refiner.config, min_score=float(threshold))
    boxes = getattr(predictor, "box_stage", None)
    if boxes is not None and threshold > boxes.config.min_score:
        boxes.config = replace(boxes.config, min_score=float(threshold))


def robot_frame(cfg, calib):
    """``(R, t_m)`` of ``cfg.handeye`` (easy_handeye's YAML), or ``None``; it needs a
    calibration (:class:`~loop_core.errors.ConfigError` otherwise)."""
    from loop_core.errors import ConfigError

    if not cfg.get("handeye"):
        return None
    if calib is None:
        raise ConfigError(f"handeye={cfg.handeye} needs calibration=... too (the camera's pose "
                          f"over the table comes from loop calibrate)")
    from loop_core.cell.calibration import read_handeye

    handeye = read_handeye(cfg.handeye)
    print(f"poses in the robot's base frame too ({cfg.handeye})")
    return handeye


def main(cfg) -> int:
    import json
    from itertools import islice
    from pathlib import Path

    import cv2
    from tqdm.auto import tqdm

    from loop_core.draw import draw_obbs
    from loop_core.io import atomic_open, atomic_write_bytes, atomic_write_json
    from loop_core.methods import loop_predictor
    from loop_core.model_health import warning
    from loop_core.model_io import classes_of
    from loop_core.views_check import note as views_note
    from loop_core.box_stage.check import note as box_note

    from loop_core.device import announce

    check_images(cfg.images)  # before the model is loaded and out made
    announce()
    predictor, meta = loop_predictor(cfg.checkpoint, batch_size=int(cfg.batch_size),
                                     wrapper_overrides=cfg.get("wrapper") or None)
    names = [c.name for c in classes_of(meta)]
    threshold, how = resolve_threshold(cfg.score_threshold, meta)
    print(f"score_threshold {threshold:g} ({how})")
    print(views_note(getattr(predictor, "views", ()), meta.get("views_check")))
    boxes = box_note(getattr(predictor, "box_stage", None) is not None, meta.get("box_check"))
    if boxes:
        print(boxes)
    weak = warning(meta)
    if weak:
        print(weak)
    refine_only_output(predictor, threshold)
    refiner = getattr(predictor, "pose_refiner", None)
    if refiner is not None:
        from loop_core.pose.check import off_note

        note = off_note(refiner.off, names)
        if note:
            print(note)
    # the pose stage checked on these images (loop_core.pose.shift): on the first ones before
    # anything is written, then on every image after them
    window, check, checked = int(cfg.get("self_check", 0)), None, []
    if refiner is not None and window > 0:
        from loop_core.pose.shift import first_images_check

        check, checked = first_images_check(
            predictor, (im for _, im in islice(frames_of(cfg.images), window)),
            (meta.get("pose_check") or {}).get("fits"), names, int(cfg.batch_size))
        if check is not None and check.shifted:
            print(check.note(check.shifted))
            checked = []  # predicted again with those parts off
    scored = predictor
    if check is not None:  # every image the check has not counted yet, counted as it is predicted
        from loop_core.pose.shift import CheckedPredictor

        scored = CheckedPredictor(predictor, check, skip=0 if checked else check.images)
    calib = None
    if cfg.get("calibration"):
        from loop_core.cell.calibration import Calibration

        calib = Calibration.load(cfg.calibration)
        print(f"poses in table millimetres too ({cfg.calibration}: "
              f"{calib.mm_per_px():.3f} mm per pixel at the image centre)")
    handeye = robot_frame(cfg, calib)
    out = Path(cfg.out)
    stream = frames_of(cfg.images)
    tally = Tally(names, threshold)
    each = bool(cfg.get("list_images", True))  # the per-image lines are the progress then
    with atomic_open(out / "predictions.jsonl", "w") as fh, \
            tqdm(desc="predict", unit="img", disable=each or not cfg.progress) as bar:
        written = 0
        while chunk := list(islice(stream, int(cfg.batch_size))):
            # the check's own predictions where nothing was switched off: not run twice
            ahead = checked[written:written + len(chunk)]
            rest = [im for _, im in chunk[len(ahead):]]
            preds = ahead + (scored(rest) if rest else [])
            written += len(chunk)
            for (name, image), pred in zip(chunk, preds):
                keep = pred["score"] >= threshold
                obb, cls, score = pred["obb"][keep], pred["cls"][keep], pred["score"][keep]
                tally.add(pred["cls"], pred["score"], keep)
                fh.write(json.dumps(frame_record(name, image.shape, obb, cls, score, names,
                                                 calib, handeye)) + "\n")
                if cfg.render:
                    canvas = draw_obbs(image.copy(), obb, cls, names, score)
                    ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    atomic_write_bytes(out / "rendered" / f"{Path(name).stem}.jpg", buf.tobytes())
                if each:
                    print(image_line(name, pred["cls"], keep, names), flush=True)
            bar.update(len(chunk))
    summary = tally.summary()
    if check is not None:  # each part the check switched the stage off for, after how many images
        summary["pose_stage_off_here"] = {names[c]: at for c, at in
                                          zip(check.shifted, check.shifted_at)}
    atomic_write_json(out / "summary.json", summary)
    per_image = summary["parts_per_image"]
    classes = ", ".join(f"{n} {k}" for n, k in summary["per_class"].items() if k)
    print(f"{summary['images']} images, {summary['parts']} parts (per image: mean "
          f"{per_image['mean']:.1f}, min {per_image['min']}, max {per_image['max']})"
          + (f": {classes}" if classes else ""))
    print(f"{summary['under_threshold']} of {summary['detections']} detections under "
          f"score_threshold={threshold:g}")
    stored = (meta.get("score_threshold") or {}).get("value")
    # a threshold chosen on the validation frames needs no hint: the detections under it are
    # mostly wrong ones there (the wrapper keeps up to max_detections per image)
    hint = None if how.startswith("auto: it maximised") else tally.hint(stored)
    if hint:
        print(hint)
    print(f"-> {out / 'predictions.jsonl'}, {out / 'summary.json'}"
          + (f", {out / 'rendered'}/" if cfg.render else ""))
    return 0
