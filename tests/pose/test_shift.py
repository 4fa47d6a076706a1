"""loop_core.pose.shift: the pose stage checked on the images it is given, without labels: a part
whose confident fits are accepted far less often than on the validation frames keeps the
detector's poses for the run."""

from __future__ import annotations

import numpy as np
import pytest

from loop_core.pose.shift import (MIN_FITS, SHIFT_FRACTION, ShiftCheck, counts_record,
                                  first_images_check, fit_counts, shifted_parts)

NAMES = ["spanner", "hammer", "clip"]


def _pred(cls, score, ok, ncc=None):
    cls = np.asarray(cls, np.int64)
    ncc = np.full(len(cls), 0.5) if ncc is None else np.asarray(ncc, float)
    return {"obb": np.zeros((len(cls), 5)), "cls": cls, "score": np.asarray(score, float),
            "pose_ok": np.asarray(ok, bool), "pose_ncc": ncc}


def test_fit_counts_count_the_fits_of_confident_detections():
    preds = [_pred([0, 0, 1, 2], [0.9, 0.2, 0.5, 0.8], [True, True, False, True],
                   [0.9, 0.9, 0.2, np.nan]),  # clip: no fit ran (its part off, no template)
             _pred([0], [0.3], [False]),
             {"obb": np.zeros((1, 5)), "cls": np.array([1]), "score": np.array([0.9])}]  # no stage
    counts = fit_counts(preds, 3, 0.3)
    assert counts.tolist() == [[1, 2], [0, 1], [0, 0]]  # 0.2 is under min_score
    assert fit_counts(preds, 3, 0.0).tolist() == [[2, 3], [0, 1], [0, 0]]
    record = counts_record(counts, NAMES, 0.3)
    assert record == {"min_score": 0.3, "parts": {"spanner": {"accepted": 1, "fitted": 2},
                                                  "hammer": {"accepted": 0, "fitted": 1},
                                                  "clip": {"accepted": 0, "fitted": 0}}}


def test_a_part_whose_fits_fail_far_more_often_than_on_validation_is_shifted():
    """The figures of BENCHMARKS.md: the Rokey test shoot's spanner (20% of its confident fits
    accepted against 81% on the validation frames) is shifted; the user video's second table
    (80% against 100%, its lowest) is not; a part seen too rarely here is not judged."""
    record = counts_record(np.array([[48, 59], [30, 30], [5, 10]]), NAMES, 0.3)
    here = np.array([[11, 54], [24, 30], [0, MIN_FITS - 1]])
    assert shifted_parts(here, record, NAMES) == [0]
    assert SHIFT_FRACTION == 0.5
    assert shifted_parts(here, record, NAMES, fraction=0.9) == [0, 1]  # hammer 0.8 < 0.9 x 1.0
    assert shifted_parts(np.array([[0, 9], [0, 9], [0, 9]]), None, NAMES) == []
    # no fit on the validation frames: nothing to compare with
    empty = counts_record(np.zeros((3, 2), np.int64), NAMES, 0.3)
    assert shifted_parts(np.array([[0, 20], [0, 20], [0, 20]]), empty, NAMES) == []


class _Refined:
    """A predictor with a pose stage: per image, one spanner and one hammer, confident; the
    spanner's fit accepted on ``ok_images`` of them."""

    def __init__(self, ok_images: int):
        from loop_core.pose.stage import PoseRefiner

        self.pose_refiner = PoseRefiner([None] * 3, [1] * 3, off=[2])
        self.ok_images, self.seen = ok_images, 0

    def __call__(self, images):
        out = []
        for _ in images:
            out.append(_pred([0, 1], [0.9, 0.8], [self.seen < self.ok_images, True]))
            self.seen += 1
        return out


def test_first_images_check_switches_the_shifted_parts_off_before_anything_is_written():
    record = counts_record(np.array([[48, 59], [30, 30], [0, 0]]), NAMES, 0.3)
    predictor = _Refined(ok_images=3)
    check, preds = first_images_check(predictor, (np.zeros((8, 8, 3)) for _ in range(20)),
                                      record, NAMES, batch=8)
    assert predictor.seen == 20 and check.shifted == [0] and check.images == 20
    assert len(preds) == 20 and [p["pose_ok"][0] for p in preds[2:4]] == [True, False]
    assert predictor.pose_refiner.off == {0, 2}  # the part off since training stays off
    note = check.note(check.shifted)
    assert "off for 1 part(s) from here on: after 20 images" in note
    assert "spanner 3/20 against 48/59" in note and check.note([]) is None
    steady = _Refined(ok_images=20)
    check, _ = first_images_check(steady, [np.zeros((8, 8, 3))] * 20, record, NAMES)
    assert check.shifted == [] and steady.pose_refiner.off == {2}
    # a checkpoint without the record (trained before it): nothing is run
    older = _Refined(ok_images=0)
    assert first_images_check(older, [np.zeros((8, 8, 3))] * 20, None, NAMES) == (None, [])
    assert older.seen == 0


def test_a_part_first_seen_after_the_first_images_is_judged_once_seen_often_enough():
    """The Rokey test shoot's spanner first lies on its 41st photograph: the check goes on
    counting the images written and switches a part off once it has MIN_FITS fits."""
    from loop_core.pose.stage import PoseRefiner

    record = counts_record(np.array([[48, 59], [30, 30], [0, 0]]), NAMES, 0.3)
    refiner = PoseRefiner([None] * 3, [1] * 3)
    check = ShiftCheck(refiner, record, NAMES)
    hammer_only = [_pred([1], [0.9], [True])] * 10
    assert check.add(hammer_only) == [] and refiner.off == frozenset()
    failing = [_pred([0], [0.9], [False])]
    for k in range(MIN_FITS - 1):
        assert check.add(failing) == []  # too few fits yet to judge
    assert check.add(failing) == [0] and refiner.off == {0}
    assert check.shifted_at == [10 + MIN_FITS]
    assert check.add(failing) == []  # switched off once
    # its counts are for the confident detections only (keep_score's, or the stage's min_score)
    low = ShiftCheck(PoseRefiner([None] * 3, [1] * 3), record, NAMES)
    low.add([_pred([0] * 20, [0.2] * 20, [False] * 20)])
    assert low.shifted == [] and low.counts.tolist() == [[0, 0], [0, 0], [0, 0]]
