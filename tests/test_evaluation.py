"""Tests of loop_core.evaluation against hand-computed cases and an independent reference."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from tests.scored import one_image_result

from loop_core.evaluation import (
    PR_THRESHOLDS,
    OBBEvaluator,
    average_precision,
    class_table_kwargs,
    evaluate,
)


def img(obb=(), cls=(), score=None):
    d = {"obb": np.asarray(obb, dtype=float).reshape(-1, 5), "cls": np.asarray(cls, dtype=int)}
    if score is not None:
        d["score"] = np.asarray(score, dtype=float)
    return d


def box(x, y, w=20.0, h=10.0, t=0.0):
    return [x, y, w, h, t]


FAR = box(900, 900)  # overlaps nothing in these tests


# --------------------------------------------------------------------------- matching rules


def test_duplicate_is_false_positive_and_first_ranked_wins():
    gts = [img([box(50, 50)], [0])]
    # the higher-scored prediction is shifted (IoU 0.6), the lower one is exact (IoU 1)
    preds = [img([box(54, 50), box(50, 50)], [0, 0], [0.9, 0.8])]
    r = evaluate(gts, preds, 1)
    c = r["per_class"][0]
    assert (c["tp"], c["fp"], c["num_gt"], c["num_pred"]) == (1, 1, 1, 2)
    assert c["precision"] == pytest.approx(0.5)
    assert c["recall"] == pytest.approx(1.0)
    assert c["fscore"] == pytest.approx(2 * 0.5 * 1 / 1.5)
    # IoU of the TP is the shifted one's: overlap 16x10 over union 24x10
    assert c["iou"] == pytest.approx(16 / 24)
    assert c["ap"] == pytest.approx(1.0)  # recall 1 reached at precision 1


def test_equal_scores_tie_broken_by_input_order():
    gts = [img([box(50, 50)], [0])]
    preds = [img([box(54, 50), box(50, 50)], [0, 0], [0.7, 0.7])]
    assert evaluate(gts, preds, 1)["per_class"][0]["iou"] == pytest.approx(16 / 24)
    preds = [img([box(50, 50), box(54, 50)], [0, 0], [0.7, 0.7])]
    assert evaluate(gts, preds, 1)["per_class"][0]["iou"] == pytest.approx(1.0)


def test_prediction_takes_its_best_gt_even_if_already_matched():
    # GT a at x=50, GT b at x=56. P1 (0.9) sits on a. P2 (0.8) at x=51 overlaps a best (already
    # taken, IoU 19/21) and b enough to pass (IoU 15/25): VOC still makes it a false positive.
    gts = [img([box(50, 50), box(56, 50)], [0, 0])]
    preds = [img([box(50, 50), box(51, 50)], [0, 0], [0.9, 0.8])]
    c = evaluate(gts, preds, 1)["per_class"][0]
    assert (c["tp"], c["fp"]) == (1, 1)
    assert c["recall"] == pytest.approx(0.5)


def test_wrong_class_is_fp_in_its_class_and_a_miss_in_the_other():
    gts = [img([box(50, 50)], [0])]
    preds = [img([box(50, 50)], [1], [0.9])]
    r = evaluate(gts, preds, 2)
    c0, c1 = r["per_class"]
    assert (c0["tp"], c0["fp"], c0["num_gt"], c0["num_pred"]) == (0, 0, 1, 0)
    assert c0["precision"] == 0.0 and c0["recall"] == 0.0 and c0["fscore"] == 0.0
    assert c0["ap"] == 0.0 and c0["iou"] == 0.0
    assert (c1["tp"], c1["fp"], c1["num_gt"], c1["num_pred"]) == (0, 1, 0, 1)
    assert c1["precision"] == 0.0
    assert c1["recall"] is None and c1["fscore"] is None and c1["ap"] is None
    assert c1["iou"] is None
    assert r["mAP"] == 0.0  # only class 0 has ground truth
    g = r["groups"]["global"]
    assert g["precision"] == pytest.approx(0.0)  # both classes define precision: 0 and 0
    assert g["recall"] == pytest.approx(0.0)  # only class 0 defines recall
    assert g["ap"] == pytest.approx(0.0)


def test_iou_threshold_is_a_parameter():
    gts = [img([box(50, 50)], [0])]
    preds = [img([box(54, 50)], [0], [0.9])]  # IoU 2/3
    assert evaluate(gts, preds, 1)["per_class"][0]["tp"] == 1
    assert evaluate(gts, preds, 1, iou_threshold=0.7)["per_class"][0]["tp"] == 0


# --------------------------------------------------------------------------- OIoU and symmetry


def test_half_turned_prediction():
    gts = [img([box(50, 50, 30, 10, 0.3)], [0])]
    preds = [img([box(50, 50, 30, 10, 0.3 + math.pi)], [0], [0.9])]
    c = evaluate(gts, preds, 1, symmetry=[2])["per_class"][0]
    assert c["tp"] == 1
    assert c["iou"] == pytest.approx(1.0)
    assert c["oiou"] == pytest.approx(1.0)
    assert c["oiou_raw"] == pytest.approx(0.0, abs=1e-12)
    # the same prediction for a class of order 1 is penalised in both
    c1 = evaluate(gts, preds, 1, symmetry=[1])["per_class"][0]
    assert c1["oiou"] == pytest.approx(0.0, abs=1e-12)
    assert evaluate(gts, preds, 1)["per_class"][0]["oiou"] == pytest.approx(0.0, abs=1e-12)


def test_quarter_turn_and_round_classes():
    turned = math.radians(60)
    gts = [img([box(50, 50, 20, 20, 0.0), box(200, 50, 20, 20, 0.0)], [0, 1])]
    preds = [img([box(50, 50, 20, 20, math.pi / 2), box(200, 50, 20, 20, turned)], [0, 1],
                 [0.9, 0.9])]
    r = evaluate(gts, preds, 2, symmetry=[4, 0])
    sq, rnd = r["per_class"]
    assert sq["iou"] == pytest.approx(1.0)
    assert sq["oiou"] == pytest.approx(1.0)
    assert sq["oiou_raw"] == pytest.approx(0.0, abs=1e-12)
    # a square turned by 60 degrees: IoU < 1; round class: no angle penalty at all
    assert 0.5 < rnd["iou"] < 1.0
    assert rnd["oiou"] == pytest.approx(rnd["iou"])
    assert rnd["oiou_raw"] == pytest.approx(rnd["iou"] * 0.5)


def test_small_heading_error_oiou():
    gts = [img([box(50, 50, 40, 10, 0.0)], [0])]
    d = math.radians(5)
    preds = [img([box(50, 50, 40, 10, 2 * math.pi - d)], [0], [1.0])]  # across the wrap
    c = evaluate(gts, preds, 1, symmetry=[1])["per_class"][0]
    assert c["oiou"] == pytest.approx(c["iou"] * math.cos(d))
    assert c["oiou_raw"] == pytest.approx(c["iou"] * math.cos(d))


# --------------------------------------------------------------------------- empty cases


def test_empty_images_and_classes_without_ground_truth():
    gts = [img(), img([box(50, 50)], [0]), img(), img([box(50, 50)], [0])]
    preds = [img(score=[]), img([box(50, 50)], [0], [0.8]), img([FAR], [0], [0.3]),
             img(score=[])]
    r = evaluate(gts, preds, 3, class_names=["a", "b", "c"])
    a, b, c = r["per_class"]
    assert r["num_images"] == 4
    assert (a["tp"], a["fp"], a["num_gt"]) == (1, 1, 2)
    assert a["precision"] == pytest.approx(0.5) and a["recall"] == pytest.approx(0.5)
    # classes with neither ground truth nor predictions: not evaluated, count nowhere
    for row in (b, c):
        assert all(row[m] is None for m in ("precision", "recall", "fscore", "iou", "oiou", "ap"))
        assert (row["tp"], row["fp"], row["num_gt"], row["num_pred"]) == (0, 0, 0, 0)
    assert r["mAP"] == pytest.approx(a["ap"])
    assert r["groups"]["global"]["precision"] == pytest.approx(0.5)
    assert r["groups"]["global"]["num_classes_evaluated"] == 1


def test_no_images_at_all():
    r = evaluate([], [], 2)
    assert r["mAP"] is None and r["num_images"] == 0
    assert all(v["precision"] is None for v in r["per_class"])
    json.dumps(r, allow_nan=False)


def test_no_predictions_anywhere():
    gts = [img([box(50, 50)], [0])]
    r = evaluate(gts, [img(score=[])], 1)
    c = r["per_class"][0]
    assert c["precision"] == 0.0 and c["recall"] == 0.0 and c["ap"] == 0.0
    assert r["mAP"] == 0.0


# --------------------------------------------------------------------------- AP and thresholds


def ranking_case():
    """One class, 4 GTs in 2 images; ranked predictions TP, FP, TP, FP, TP (scores 0.9..0.5)."""
    gts = [img([box(50, 50), box(150, 50)], [0, 0]), img([box(50, 50), box(150, 50)], [0, 0])]
    preds = [img([box(50, 50), FAR, box(150, 50)], [0, 0, 0], [0.9, 0.8, 0.5]),
             img([box(50, 50), FAR], [0, 0], [0.7, 0.6])]
    return gts, preds


def test_ap_hand_computed_both_methods():
    gts, preds = ranking_case()
    # cumulative: P = 1, 1/2, 2/3, 1/2, 3/5 at R = 1/4, 1/4, 1/2, 1/2, 3/4
    all_point = 0.25 * 1 + 0.25 * (2 / 3) + 0.25 * 0.6 + 0.25 * 0.0
    voc07 = (3 * 1.0 + 3 * (2 / 3) + 2 * 0.6 + 3 * 0.0) / 11
    assert evaluate(gts, preds, 1)["per_class"][0]["ap"] == pytest.approx(all_point)
    assert evaluate(gts, preds, 1, ap_method="voc07")["per_class"][0]["ap"] == pytest.approx(voc07)
    assert evaluate(gts, preds, 1)["mAP"] == pytest.approx(all_point)


def test_average_precision_function_edges():
    assert average_precision([], []) == 0.0
    assert average_precision([1.0], [1.0]) == pytest.approx(1.0)
    assert average_precision([1.0], [1.0], "voc07") == pytest.approx(1.0)
    assert average_precision([0.5, 0.5], [1.0, 0.5]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="ap_method"):
        average_precision([1.0], [1.0], "coco")


def test_score_threshold_changes_pr_not_ap():
    gts, preds = ranking_case()
    full = evaluate(gts, preds, 1)["per_class"][0]
    cut = evaluate(gts, preds, 1, score_threshold=0.65)["per_class"][0]
    assert (full["tp"], full["num_pred"]) == (3, 5)
    assert (cut["tp"], cut["num_pred"]) == (2, 3)  # 0.9 TP, 0.8 FP, 0.7 TP kept
    assert cut["precision"] == pytest.approx(2 / 3) and cut["recall"] == pytest.approx(0.5)
    assert full["precision"] == pytest.approx(0.6) and full["recall"] == pytest.approx(0.75)
    assert cut["ap"] == pytest.approx(full["ap"])
    # everything cut: no predictions left, ground truth present -> P = R = 0, AP unchanged
    none = evaluate(gts, preds, 1, score_threshold=0.95)["per_class"][0]
    assert none["precision"] == 0.0 and none["recall"] == 0.0 and none["ap"] == full["ap"]


def test_pr_curve_points():
    gts, preds = ranking_case()
    r = evaluate(gts, preds, 1)
    curve = r["pr_curve"]
    assert curve["thresholds"] == list(PR_THRESHOLDS)
    assert len(PR_THRESHOLDS) == 21 and PR_THRESHOLDS[0] == 0.0 and PR_THRESHOLDS[-1] == 1.0
    pc = curve["per_class"][0]
    at = {t: i for i, t in enumerate(PR_THRESHOLDS)}
    assert pc["num_pred"][at[0.5]] == 5 and pc["precision"][at[0.5]] == pytest.approx(0.6)
    assert pc["num_pred"][at[0.55]] == 4 and pc["recall"][at[0.55]] == pytest.approx(0.5)
    assert pc["num_pred"][at[0.7]] == 3 and pc["precision"][at[0.7]] == pytest.approx(2 / 3)
    assert pc["num_pred"][at[0.9]] == 1 and pc["precision"][at[0.9]] == pytest.approx(1.0)
    assert pc["num_pred"][at[0.95]] == 0 and pc["recall"][at[0.95]] == 0.0
    assert curve["groups"]["global"]["precision"] == pc["precision"]


# --------------------------------------------------------------------------- groups


def test_group_rows_are_means_of_their_classes():
    # class k has 2 GTs; predictions give recalls 1, 0.5, 0.5, 0 and precisions 1, 1, 0.5, 0
    gts = [img([box(50, 50), box(150, 50), box(50, 150), box(150, 150), box(50, 250),
                box(150, 250), box(50, 350), box(150, 350)], [0, 0, 1, 1, 2, 2, 3, 3])]
    preds = [img([box(50, 50), box(150, 50), box(50, 150), box(50, 250), FAR, FAR],
                 [0, 0, 1, 2, 2, 3], [0.9, 0.9, 0.9, 0.9, 0.8, 0.8])]
    textured = [False, True, False, True]
    r = evaluate(gts, preds, 4, textured=textured, class_names=list("abcd"))
    pc = r["per_class"]
    assert [c["recall"] for c in pc] == pytest.approx([1.0, 0.5, 0.5, 0.0])
    assert [c["precision"] for c in pc] == pytest.approx([1.0, 1.0, 0.5, 0.0])
    g = r["groups"]
    assert set(g) == {"Untextured", "Textured", "global"}
    assert g["Untextured"]["classes"] == ["a", "c"] and g["Textured"]["classes"] == ["b", "d"]
    for m in ("precision", "recall", "fscore", "iou", "oiou", "oiou_raw", "ap"):
        assert g["Untextured"][m] == pytest.approx((pc[0][m] + pc[2][m]) / 2)
        assert g["Textured"][m] == pytest.approx((pc[1][m] + pc[3][m]) / 2)
        assert g["global"][m] == pytest.approx(np.mean([c[m] for c in pc]))
    assert g["global"]["ap"] == pytest.approx(r["mAP"])
    assert g["global"]["tp"] == 4 and g["global"]["num_gt"] == 8 and g["global"]["num_pred"] == 6
    assert r["micro"]["precision"] == pytest.approx(4 / 6)
    assert "Textured" not in evaluate(gts, preds, 4)["groups"]


def test_class_table_kwargs():
    from loop_core.data.model import ClassInfo

    table = [ClassInfo("glue", 2.0, 1, True), ClassInfo("box_brown", 1.5, 2, False)]
    kw = class_table_kwargs(table)
    assert kw == {"num_classes": 2, "symmetry": [1, 2], "class_names": ["glue", "box_brown"],
                  "textured": [True, False]}
    gts = [img([box(50, 50)], [1])]
    preds = [img([box(50, 50, t=math.pi)], [1], [0.9])]
    assert evaluate(gts, preds, **kw)["per_class"][1]["oiou"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- streaming, JSON, errors


def random_scene(rng, frames=20, classes=4, per_image=6):
    gts, preds = [], []
    for _ in range(frames):
        n = rng.integers(0, per_image + 1)
        g = np.column_stack([rng.uniform(0, 300, (n, 2)), rng.uniform(10, 40, (n, 2)),
                             rng.uniform(0, 2 * np.pi, n)])
        gc = rng.integers(0, classes, n)
        keep = rng.random(n) < 0.8
        p = g[keep] + np.column_stack([rng.normal(0, 3, (keep.sum(), 2)),
                                       rng.normal(0, 2, (keep.sum(), 2)),
                                       rng.normal(0, 0.3, keep.sum())])
        p[:, 2:4] = np.abs(p[:, 2:4])
        pc = gc[keep].copy()
        flip = rng.random(len(pc)) < 0.1
        pc[flip] = rng.integers(0, classes, flip.sum())
        extra = rng.integers(0, 3)
        p = np.vstack([p, np.column_stack([rng.uniform(0, 300, (extra, 2)),
                                           rng.uniform(10, 40, (extra, 2)),
                                           rng.uniform(0, 6, extra)])])
        pc = np.concatenate([pc, rng.integers(0, classes, extra)])
        # duplicates of a few predictions
        dup = rng.random(len(p)) < 0.15
        p = np.vstack([p, p[dup] + rng.normal(0, 1, (dup.sum(), 5))])
        p[:, 2:4] = np.abs(p[:, 2:4])
        pc = np.concatenate([pc, pc[dup]])
        score = np.round(rng.random(len(p)), 2)  # rounded: plenty of ties
        gts.append(img(g, gc))
        preds.append(img(p, pc, score))
    return gts, preds


def reference_counts(gts, preds, classes, thr=0.5):
    """Naive VOC matching with shapely IoU, written independently of the module."""
    from shapely.geometry import Polygon

    from loop_core.geometry import obb_to_corners

    def iou(a, b):
        pa, pb = Polygon(obb_to_corners(a)[0]), Polygon(obb_to_corners(b)[0])
        u = pa.union(pb).area
        return pa.intersection(pb).area / u if u > 0 else 0.0

    out = []
    for c in range(classes):
        dets = [(-p["score"][k], i, k) for i, p in enumerate(preds) for k in range(len(p["cls"]))
                if p["cls"][k] == c]
        dets.sort(key=lambda d: d[0])  # stable: input order on ties
        taken = set()
        flags = []
        for _, i, k in dets:
            best, best_j = -1.0, None
            for j in range(len(gts[i]["cls"])):
                if gts[i]["cls"][j] == c:
                    v = iou(preds[i]["obb"][k], gts[i]["obb"][j])
                    if v > best:
                        best, best_j = v, j
            ok = best_j is not None and best > thr and (i, best_j) not in taken
            if ok:
                taken.add((i, best_j))
            flags.append(ok)
        num_gt = sum(int((g["cls"] == c).sum()) for g in gts)
        flags = np.array(flags, bool)
        cum = np.cumsum(flags)
        ap = None
        if num_gt:
            rec = cum / num_gt
            prec = cum / np.arange(1, len(flags) + 1)
            # all-point interpolation as a plain loop over recall levels achieved
            ap = 0.0
            prev_r = 0.0
            for k in range(len(flags)):
                if rec[k] > prev_r:
                    ap += (rec[k] - prev_r) * prec[k:].max()
                    prev_r = rec[k]
        out.append({"tp": int(flags.sum()), "fp": int((~flags).sum()), "num_gt": num_gt, "ap": ap})
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_independent_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    gts, preds = random_scene(rng)
    r = evaluate(gts, preds, 4)
    ref = reference_counts(gts, preds, 4)
    for c in range(4):
        got = r["per_class"][c]
        assert (got["tp"], got["fp"], got["num_gt"]) == (ref[c]["tp"], ref[c]["fp"], ref[c]["num_gt"])
        if ref[c]["ap"] is None:
            assert got["ap"] is None
        else:
            assert got["ap"] == pytest.approx(ref[c]["ap"], abs=1e-12)


def test_streaming_equals_functional_and_reset():
    rng = np.random.default_rng(7)
    gts, preds = random_scene(rng, frames=30)
    kw = dict(symmetry=[1, 2, 4, 0], textured=[True, False, True, False], score_threshold=0.3)
    whole = evaluate(gts, preds, 4, **kw)
    ev = OBBEvaluator(4, **kw)
    ev.process(gts[:3], preds[:3])
    ev.reset()
    for s in range(0, 30, 7):
        ev.process(gts[s:s + 7], preds[s:s + 7])
    assert ev.num_images == 30
    assert ev.evaluate() == whole


def test_result_is_plain_json():
    rng = np.random.default_rng(3)
    gts, preds = random_scene(rng)
    r = evaluate(gts, preds, 4, textured=[True, True, False, False])
    text = json.dumps(r, allow_nan=False)
    assert json.loads(text) == r


@pytest.mark.parametrize("bad, match", [
    (dict(gts=[img([box(1, 1)], [0])], preds=[]), "prediction dict per image"),
    (dict(gts=[img([box(1, 1)], [5])], preds=[img(score=[])]), "outside 0..1"),
    (dict(gts=[{"obb": np.zeros((1, 4)), "cls": [0]}], preds=[img(score=[])]), r"\(N, 5\)"),
    (dict(gts=[img()], preds=[{"obb": np.zeros((1, 5)), "cls": [0]}]), "score"),
    (dict(gts=[img()], preds=[img([box(1, 1)], [0, 0], [0.5])]), "one class per box"),
    (dict(gts=[img()], preds=[img([box(1, 1)], [0], [np.nan])]), "NaN"),
    (dict(gts=[img([box(1, 1, -2)], [0])], preds=[img(score=[])]), "negative width"),
])
def test_bad_input_names_the_image_and_fix(bad, match):
    with pytest.raises((ValueError, KeyError, TypeError), match=match):
        evaluate(bad["gts"], bad["preds"], 2)


def test_bad_parameters():
    with pytest.raises(ValueError, match="ap_method"):
        evaluate([], [], 1, ap_method="coco")
    with pytest.raises(ValueError, match="one order per class"):
        evaluate([], [], 2, symmetry=[1])
    with pytest.raises(ValueError, match="textured"):
        evaluate([], [], 2, textured=[True])


def test_pose_errors_of_true_positives():
    """Centre and heading errors of the true positives, flips counted modulo the period."""
    import numpy as np

    from loop_core.evaluation import evaluate

    gt = np.array([[100.0, 100, 60, 20, 0.0], [300.0, 100, 60, 20, 1.0]])
    pred = np.array([[101.0, 100, 60, 20, np.pi + 0.02],   # flipped, 1 px off
                     [300.0, 102, 60, 20, 1.0 + 0.01],     # 2 px, 0.57 degree
                     [500.0, 100, 60, 20, 0.0]])           # false positive: not counted
    res = evaluate([{"obb": gt, "cls": np.array([0, 1])}],
                   [{"obb": pred, "cls": np.array([0, 1, 1]), "score": np.array([0.9, 0.8, 0.7])}],
                   num_classes=2, symmetry=[1, 1])
    g = res["pose"]["global"]
    assert g["tp"] == 2 and g["flip_rate"] == 0.5
    assert np.isclose(g["median_centre_px"], 1.5)
    # with order 2 the half turn is no flip and the heading error is 0.02 rad
    res2 = evaluate([{"obb": gt, "cls": np.array([0, 1])}],
                    [{"obb": pred, "cls": np.array([0, 1, 1]), "score": np.array([0.9, 0.8, 0.7])}],
                    num_classes=2, symmetry=[2, 1])
    p0 = res2["pose"]["per_class"][0]
    assert p0["flip_rate"] == 0.0 and p0["flip_rate_raw"] == 1.0
    assert np.isclose(p0["median_heading_deg"], np.degrees(0.02))
    assert res2["pose"]["per_class"][1]["tp"] == 1


# -- the score threshold that maximises the F-score (loop train stores it) ------------------------

def test_best_score_threshold_maximises_pooled_f():
    from loop_core.evaluation import best_score_threshold

    # 4 right detections scored 0.12-0.3, 6 wrong ones under 0.06: keep score >= 0.1
    best = best_score_threshold(one_image_result([0.3, 0.2, 0.15, 0.12],
                                                 [0.05, 0.04, 0.03, 0.02, 0.02, 0.02]))
    assert best["score_threshold"] == pytest.approx(0.1)
    assert best["fscore"] == pytest.approx(1.0) and best["recall"] == pytest.approx(1.0)
    # a threshold of 0.3 (the old default) would have kept one of the four
    assert best_score_threshold(one_image_result([], [0.5])) is None  # no ground truth
    assert best_score_threshold(one_image_result([0.0], [])) is not None


def test_best_score_threshold_is_none_without_a_true_positive():
    from loop_core.evaluation import best_score_threshold, evaluate

    gts = [{"obb": np.array([[20.0, 20, 20, 10, 0]]), "cls": np.array([0])}]
    preds = [{"obb": np.array([[200.0, 200, 20, 10, 0]]), "cls": np.array([0]),
              "score": np.array([0.9])}]
    assert best_score_threshold(evaluate(gts, preds, 1)) is None
