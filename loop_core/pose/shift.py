"""The pose stage checked on the images it is given, without labels.

A template learnt on the training tables can fail to describe its part on a new table: other
light, another wood, or (a data set of *kinds* of tool) another instance of the kind. The check
at the end of training (:mod:`loop_core.pose.check`) cannot see that, for its validation frames
come from the training videos. The new images themselves show it, in how often the part's fits
fail: of the confident detections (scoring at least ``keep_score``, which the stage never drops,
so a failed fit is still seen) the stage accepts a fit for most on the validation frames and for
few on a table where its template does not fit. On the Rokey photographs (BENCHMARKS.md, issue
36) the Adjustable_spanner's fits were accepted for 81% of its confident detections on the
validation frames and 20% on the test shoot, where the stage cost it 0.755 -> 0.571 AP. On the
user video's second table the shares over the whole video were 80-100% (100% on the validation
frames) and the stage serves the parts' poses there; in its first 32 frames the Cutting_pliers'
were 1 of 8, and with them switched off their recall rose from 0.93 to 1.0.

So :func:`loop_core.train.check_pose_stage` records, per part, how many of its confident
detections the stage fitted on the validation frames and how many of those fits it accepted
(``meta["pose_check"]["fits"]``), and ``loop predict`` counts the same on the images it is given
(:class:`ShiftCheck`): first on the first ``self_check`` images, before it writes anything
(:func:`first_images_check`), then on each image it writes. A part whose share of accepted fits
is under :data:`SHIFT_FRACTION` of its validation share, over at least :data:`MIN_FITS` confident
detections, keeps the detector's poses from then on (:attr:`loop_core.pose.stage.PoseRefiner.off`)
and the log says why: a part seen in the first images is decided before any of its poses is
written; a part that turns up later, once it has been seen often enough.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

#: a part whose share of accepted fits on the new images is under this fraction of its share on
#: the validation frames keeps the detector's poses
SHIFT_FRACTION = 0.5
#: fewest confident detections of a part on the new images to judge it by
MIN_FITS = 8


def fit_counts(preds: Iterable[dict], num_classes: int, min_score: float) -> np.ndarray:
    """Per class, ``[accepted, fitted]``: of the refined predictions (``pose_ncc`` finite: a fit
    ran) scoring at least ``min_score``, how many the stage fitted and how many of those fits it
    accepted (``pose_ok``). ``(num_classes, 2)`` int64; predictions without ``pose_ncc`` (no
    stage) count nothing."""
    counts = np.zeros((num_classes, 2), dtype=np.int64)
    for pred in preds:
        if "pose_ncc" not in pred:
            continue
        fitted = np.isfinite(pred["pose_ncc"]) & (np.asarray(pred["score"]) >= min_score)
        cls = np.asarray(pred["cls"], dtype=np.int64)
        np.add.at(counts[:, 1], cls[fitted], 1)
        np.add.at(counts[:, 0], cls[fitted & np.asarray(pred["pose_ok"], dtype=bool)], 1)
    return counts


def counts_record(counts: np.ndarray, names: Sequence[str], min_score: float) -> dict:
    """What a checkpoint keeps of :func:`fit_counts` on the validation frames:
    ``{"min_score": s, "parts": {name: {"accepted": a, "fitted": n}}}``."""
    return {"min_score": float(min_score),
            "parts": {name: {"accepted": int(a), "fitted": int(n)}
                      for name, (a, n) in zip(names, counts)}}


def shifted_parts(counts: np.ndarray, record: dict | None, names: Sequence[str],
                  fraction: float = SHIFT_FRACTION, min_fits: int = MIN_FITS) -> list[int]:
    """The classes whose share of accepted fits in ``counts`` (:func:`fit_counts` on new images)
    is under ``fraction`` of their share on the validation frames (``record``:
    :func:`counts_record`), judged only with at least ``min_fits`` fits here and one there;
    ``[]`` without a record."""
    parts = (record or {}).get("parts") or {}
    out = []
    for c, name in enumerate(names):
        val = parts.get(name) or {}
        accepted, fitted = (int(v) for v in counts[c])
        if fitted < min_fits or not val.get("fitted"):
            continue
        if accepted / fitted < fraction * val["accepted"] / val["fitted"]:
            out.append(c)
    return out


class ShiftCheck:
    """One run's check: counts the confident fits per part of the predictions it is given
    (:meth:`add`) and switches the pose stage off (``refiner.off``) for each part once
    :func:`shifted_parts` judges it shifted against ``record`` (``meta["pose_check"]["fits"]``).
    A part is judged once it has :data:`MIN_FITS` fits; one switched off stays off
    (``shifted``, and ``shifted_at``: after how many images)."""

    def __init__(self, refiner, record: dict, names: Sequence[str]):
        self.refiner, self.record, self.names = refiner, record, list(names)
        self.min_score = max(float(record["min_score"]), refiner.config.min_score)
        self.counts = np.zeros((len(self.names), 2), dtype=np.int64)
        self.images, self.shifted, self.shifted_at = 0, [], []

    def add(self, preds: Sequence[dict]) -> list[int]:
        """Count ``preds`` (one per image); the parts switched off now (``[]`` when none)."""
        self.counts += fit_counts(preds, len(self.names), self.min_score)
        self.images += len(preds)
        now = [c for c in shifted_parts(self.counts, self.record, self.names)
               if c not in self.refiner.off]
        if now:
            self.refiner.off = frozenset(self.refiner.off) | frozenset(now)
            self.shifted += now
            self.shifted_at += [self.images] * len(now)
        return now

    def note(self, parts: Sequence[int]) -> str | None:
        """The line ``loop predict`` prints for ``parts`` switched off (``None`` when none): each
        part's accepted and fitted counts here and on the validation frames."""
        if not parts:
            return None
        val = self.record["parts"]

        def share(c):
            a, n = (int(v) for v in self.counts[c])
            v = val[self.names[c]]
            return f"{self.names[c]} {a}/{n} against {v['accepted']}/{v['fitted']}"

        return (f"pose stage off for {len(parts)} part(s) from here on: after {self.images} "
                f"images its fits of their confident detections were accepted far less often "
                f"than on the validation frames ({'; '.join(share(c) for c in parts)}): their "
                f"templates do not describe them on this table, so their poses are the "
                f"detector's (self_check off: the stage as trained)")


def first_images_check(predictor, images: Iterable[np.ndarray], record: dict | None,
                       names: Sequence[str], batch: int = 8) -> tuple[ShiftCheck | None, list]:
    """``(check, predictions)``: a :class:`ShiftCheck` of ``predictor``'s pose stage
    (:func:`loop_core.methods.loop_predictor`'s ``pose_refiner``) that has counted its
    predictions on ``images`` (``batch`` at a time), with the parts judged shifted there already
    off (``check.shifted``), and those predictions, one per image: the ones to output when
    nothing was switched off (the same model on the same images). The caller goes on adding its
    predictions of the images after them. ``(None, [])`` (nothing run) without a record or a
    refiner."""
    from itertools import islice

    refiner = getattr(predictor, "pose_refiner", None)
    if refiner is None or not record:
        return None, []
    check, stream, preds = ShiftCheck(refiner, record, names), iter(images), []
    while chunk := list(islice(stream, batch)):
        preds += predictor(chunk)
        check.add(preds[-len(chunk):])
    return check, preds


class CheckedPredictor:
    """``predictor`` whose pose stage is checked on the images it is called on after the first
    ``skip`` (which :func:`first_images_check` has counted): a predictor (same call, same
    ``pose_refiner``) that adds its predictions to ``check`` and prints :meth:`ShiftCheck.note`
    when a part is switched off (:func:`self_checked` makes one)."""

    def __init__(self, predictor, check: ShiftCheck, skip: int = 0, log=print):
        self.predictor, self.check, self.skip, self.log = predictor, check, int(skip), log
        self.pose_refiner = getattr(predictor, "pose_refiner", None)
        self.seen = 0

    def __call__(self, images) -> list:
        preds = self.predictor(images)
        now = self.check.add(preds[max(0, self.skip - self.seen):])
        self.seen += len(preds)
        if now:
            self.log(self.check.note(now))
        return preds


def self_checked(predictor, first_images: Iterable[np.ndarray], record: dict | None,
                 names: Sequence[str], log=print, batch: int = 8):
    """``(predictor, check)`` as ``loop predict`` runs it over a sequence of images that starts
    with ``first_images``: :func:`first_images_check` on them (the note logged when it switches
    a part off), then a :class:`CheckedPredictor` that goes on checking every image after them.
    Its caller predicts the whole sequence with it, first images included. ``(predictor, None)``
    without a record or a refiner."""
    check, _ = first_images_check(predictor, first_images, record, names, batch)
    if check is None:
        return predictor, None
    if check.shifted:
        log(check.note(check.shifted))
    return CheckedPredictor(predictor, check, skip=check.images, log=log), check
