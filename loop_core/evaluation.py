"""The paper's evaluation protocol (section 4.D) for oriented predictions: VOC matching, P/R/F,
mean IoU and OIoU of the true positives, AP, mAP, group rows and precision/recall curves.

Two forms, one computation:

* :func:`evaluate` (the public API of docs/architecture.md) takes whole lists of images;
* :class:`OBBEvaluator` streams: ``reset()``, ``process(gts, preds)`` per batch of images (the
  polygon IoU work happens here, batch by batch), ``evaluate()`` at the end (ranking and counting,
  cheap). This is detectron2's ``DatasetEvaluator`` shape.

Inputs, per image: ``{"obb": (N, 5), "cls": (N,)}`` for ground truths, plus ``"score": (N,)`` for
predictions (OBBs in LOOP's convention, ``loop_core.geometry``; theta in radians).

Matching (VOC, per class). The predictions of a class are ranked by descending score over the
whole dataset, ties broken by input order (image, then position in the image). Each prediction
is compared with the ground truths of its class in its image and takes the one of highest IoU
(the lowest index on a tie), whether or not that ground truth is already taken; it is a true
positive (TP) when that IoU is ``> iou_threshold`` and the ground truth is still unmatched,
otherwise a false positive (FP). Duplicates are therefore FPs, and a prediction of the wrong
class is an FP for its class and leaves its object missed in the other. Because the ranking
is by score, the predictions kept by a score threshold are a prefix of the ranking, so one
matching serves every threshold (the table's ``score_threshold`` and every point of the
precision/recall curves).

Metrics of one class ``c`` over the predictions with ``score >= score_threshold``
(``num_pred`` of them, ``tp`` true positives, ``num_gt`` ground truths of the class):

* ``precision = tp / num_pred``; 0 when there are no predictions but there are ground truths
  (the detector found nothing); ``None`` when there are neither.
* ``recall = tp / num_gt``; ``None`` when the class has no ground truth.
* ``fscore = 2 P R / (P + R)`` (0 when ``P + R = 0``); ``None`` when P or R is ``None``.
* ``iou``, ``oiou``, ``oiou_raw``: means over the TPs of the IoU, of
  ``OIoU = IoU * max(cos(dtheta), 0)`` with ``dtheta`` reduced modulo the class period
  ``2*pi / symmetry`` (order 0 = round: no angle penalty), and of the same with ``dtheta`` over
  the full turn (the paper's OIoU). 0 when the class has ground truth but no TP (as the paper's
  tables report a method that finds nothing); ``None`` when the class has no ground truth.
* ``ap``: average precision over *all* predictions (the score threshold does not apply), VOC
  all-point interpolation (``ap_method="voc_all_point"``) or the VOC2007 11-point rule
  (``"voc07"``); 0 when the class has ground truth but no prediction; ``None`` without ground
  truth.

Classes without ground truth: a class with neither ground truth nor predictions is not
evaluated (every metric ``None``) and counts nowhere. A class with predictions but no ground
truth has precision 0 (each of its predictions is an FP) and counts in the group means of
precision only; its AP is ``None`` and it is excluded from mAP.

Aggregates:

* ``mAP``: the mean AP over the classes that have ground truth (``None`` if none has).
* ``groups``: ``"Untextured"``, ``"Textured"`` (when ``textured`` flags are given) and
  ``"global"`` (always): for each metric, the mean of their classes' values, skipping ``None``
  (macro average, as in the paper's tables); counts are summed.
* ``micro``: the pooled counts of every class and the P/R/F/IoU/OIoU computed from them.
* ``pose``: ``global`` (pooled) and ``per_class`` pose errors of the true positives at or above
  the score threshold: ``flip_rate`` (heading > 90 degrees off modulo the class period),
  ``median_heading_deg``, ``p90_heading_deg``, ``median_centre_px``, ``p90_centre_px``,
  ``mean_iou``, ``tp`` (see ``_pose_row``).
* ``pr_curve``: ``thresholds`` (0.00, 0.05, ..., 1.00, the paper's precision/recall figure);
  ``per_class[c]`` with ``precision``, ``recall``, ``tp``, ``num_pred`` (one entry per threshold:
  the metrics over the predictions with ``score >= t``, same rules as above) and ``num_gt``;
  ``groups[name]`` (and ``global``, the same as ``groups["global"]``) with ``precision``,
  ``recall`` (a group's point is the mean of its classes' points) and ``num_pred``.

Every value in the result is a plain ``int``/``float``/``str``/``bool``/``None``/list/dict, so
``json.dumps(result, allow_nan=False)`` works.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from loop_core import geometry

AP_METHODS = ("voc_all_point", "voc07")
METRICS = ("precision", "recall", "fscore", "iou", "oiou", "oiou_raw", "ap")
COUNTS = ("tp", "fp", "num_gt", "num_pred")
GROUP_NAMES = ("Untextured", "Textured", "global")
PR_THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(21))


# --------------------------------------------------------------------------- small metric rules


def precision_recall_f(tp, num_pred, num_gt):
    """Precision, recall and F-score of counts, with the module's rules for empty cases.

    :param tp, num_pred, num_gt: non-negative ints (or int arrays of one shape).
    :returns: three float arrays of that shape; ``nan`` marks an undefined value (the caller
        turns it into ``None``).
    """
    tp, num_pred, num_gt = (np.asarray(x, dtype=np.float64) for x in (tp, num_pred, num_gt))
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(num_pred > 0, tp / np.maximum(num_pred, 1),
                             np.where(num_gt > 0, 0.0, np.nan))
        recall = np.where(num_gt > 0, tp / np.maximum(num_gt, 1), np.nan)
        total = precision + recall
        fscore = np.where(total > 0, 2.0 * precision * recall / np.where(total > 0, total, 1.0),
                          0.0)
    fscore = np.where(np.isnan(precision) | np.isnan(recall), np.nan, fscore)
    return precision, recall, fscore


def average_precision(recall, precision, method: str = "voc_all_point") -> float:
    """Average precision of one ranked list from its cumulative recall and precision.

    :param recall: ``(K,)`` recall after each of the K ranked predictions (non-decreasing).
    :param precision: ``(K,)`` precision after each of them.
    :param method: ``"voc_all_point"`` (area under the precision envelope, every recall change
        counted: VOC2010+) or ``"voc07"`` (mean over recall levels 0, 0.1, ..., 1 of the best
        precision at recall >= level).
    :returns: AP in ``[0, 1]``; 0 for an empty list.
    """
    if method not in AP_METHODS:
        raise ValueError(f"ap_method must be one of {AP_METHODS}, got {method!r}")
    recall = np.asarray(recall, dtype=np.float64).reshape(-1)
    precision = np.asarray(precision, dtype=np.float64).reshape(-1)
    if recall.shape != precision.shape:
        raise ValueError(f"recall {recall.shape} and precision {precision.shape} differ in shape")
    if recall.size == 0:
        return 0.0
    if method == "voc07":
        levels = np.linspace(0.0, 1.0, 11)
        # best precision at recall >= level: a suffix maximum read at the first index >= level
        suffix_max = np.maximum.accumulate(precision[::-1])[::-1]
        first = np.searchsorted(recall, levels - 1e-12, side="left")
        best = np.where(first < recall.size, suffix_max[np.minimum(first, recall.size - 1)], 0.0)
        return float(best.mean())
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    envelope = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * envelope[steps + 1]))


def class_periods(num_classes: int, symmetry: Sequence[int] | None) -> np.ndarray:
    """Angular period (radians) of each class from its symmetry order: ``(C,)`` floats.

    ``None`` means order 1 for every class (period 2*pi); order 0 (round) gives period 0.
    """
    if symmetry is None:
        return np.full(num_classes, geometry.TWO_PI)
    orders = np.asarray(symmetry)
    if orders.shape != (num_classes,):
        raise ValueError(f"symmetry must give one order per class ({num_classes}), "
                         f"got shape {orders.shape}; pass None for order 1 everywhere")
    if not np.issubdtype(orders.dtype, np.integer) or np.any(orders < 0):
        raise ValueError(f"symmetry orders must be non-negative ints (1, 2, 4, or 0 for round), "
                         f"got {orders.tolist()}")
    with np.errstate(divide="ignore"):
        return np.where(orders > 0, geometry.TWO_PI / np.maximum(orders, 1), 0.0)


def class_table_kwargs(classes) -> dict:
    """``evaluate`` keyword arguments from a class table (``loop_core.data.model.ClassInfo`` list):
    ``num_classes``, ``symmetry``, ``class_names`` and ``textured``."""
    classes = list(classes)
    return {"num_classes": len(classes), "symmetry": [int(c.symmetry) for c in classes],
            "class_names": [c.name for c in classes], "textured": [bool(c.textured) for c in classes]}


# --------------------------------------------------------------------------- input checking


def _image_arrays(item: Any, index: int, kind: str, num_classes: int, with_score: bool):
    if not isinstance(item, Mapping):
        raise TypeError(f"{kind}[{index}] is a {type(item).__name__}; each image must be a dict "
                        f"with 'obb' (N,5) and 'cls' (N,)" + (" and 'score' (N,)" if with_score else ""))
    required = ("obb", "cls", "score") if with_score else ("obb", "cls")
    missing = [k for k in required if k not in item]
    if missing:
        raise KeyError(f"{kind}[{index}] lacks {missing}; give " + ", ".join(required))
    obb = np.asarray(item["obb"], dtype=np.float64)
    if obb.size == 0:
        obb = obb.reshape(0, 5)
    if obb.ndim != 2 or obb.shape[1] != 5:
        raise ValueError(f"{kind}[{index}]['obb'] has shape {obb.shape}; expected (N, 5) rows "
                         f"(cx, cy, w, h, theta)")
    if not np.all(np.isfinite(obb)):
        raise ValueError(f"{kind}[{index}]['obb'] contains NaN or inf; drop or fix those boxes")
    if np.any(obb[:, 2:4] < 0):
        row = int(np.flatnonzero((obb[:, 2:4] < 0).any(axis=1))[0])
        raise ValueError(f"{kind}[{index}]['obb'] row {row} has a negative width or height "
                         f"({obb[row].tolist()}); sizes must be >= 0")
    cls_raw = np.asarray(item["cls"]).reshape(-1)
    if cls_raw.size and not (np.issubdtype(cls_raw.dtype, np.integer)
                             or np.all(np.mod(cls_raw.astype(np.float64), 1) == 0)):
        raise ValueError(f"{kind}[{index}]['cls'] must hold integer class ids, got {cls_raw[:5]}")
    cls = cls_raw.astype(np.int64)
    if len(cls) != len(obb):
        raise ValueError(f"{kind}[{index}]: 'cls' has {len(cls)} entries but 'obb' has "
                         f"{len(obb)} rows; give one class per box")
    if cls.size and (cls.min() < 0 or cls.max() >= num_classes):
        raise ValueError(f"{kind}[{index}]['cls'] holds ids outside 0..{num_classes - 1} "
                         f"(found {cls.min()}..{cls.max()}); check num_classes")
    if not with_score:
        return obb, cls, None
    score = np.asarray(item["score"], dtype=np.float64).reshape(-1)
    if len(score) != len(obb):
        raise ValueError(f"{kind}[{index}]: 'score' has {len(score)} entries but 'obb' has "
                         f"{len(obb)} rows; give one score per box")
    if not np.all(np.isfinite(score)):
        raise ValueError(f"{kind}[{index}]['score'] contains NaN or inf")
    return obb, cls, score


# --------------------------------------------------------------------------- the evaluator


class OBBEvaluator:
    """Streaming form of :func:`evaluate` (same parameters, same result).

    >>> ev = OBBEvaluator(num_classes=12, symmetry=orders)
    >>> for gts_batch, preds_batch in batches:
    ...     ev.process(gts_batch, preds_batch)       # lists of per-image dicts, aligned
    >>> result = ev.evaluate()

    ``process`` does the polygon IoU work (every prediction against the ground truths of its
    class in its image, ``loop_core.geometry.iou_pairs``) and keeps, per prediction, its best
    ground truth and the IoU/OIoU with it; ``evaluate`` ranks and counts.
    """

    def __init__(self, num_classes: int, iou_threshold: float = 0.5, score_threshold: float = 0.0,
                 symmetry: Sequence[int] | None = None, ap_method: str = "voc_all_point",
                 class_names: Sequence[str] | None = None, textured: Sequence[bool] | None = None):
        if int(num_classes) != num_classes or num_classes < 1:
            raise ValueError(f"num_classes must be a positive int, got {num_classes!r}")
        self.num_classes = int(num_classes)
        if not (0.0 <= float(iou_threshold) < 1.0):
            raise ValueError(f"iou_threshold must be in [0, 1), got {iou_threshold}")
        self.iou_threshold = float(iou_threshold)
        if not np.isfinite(score_threshold):
            raise ValueError(f"score_threshold must be a finite number, got {score_threshold}")
        self.score_threshold = float(score_threshold)
        if ap_method not in AP_METHODS:
            raise ValueError(f"ap_method must be one of {AP_METHODS}, got {ap_method!r}")
        self.ap_method = ap_method
        self.periods = class_periods(self.num_classes, symmetry)
        self.symmetry = (None if symmetry is None else [int(s) for s in symmetry])
        if class_names is None:
            class_names = [f"class{c}" for c in range(self.num_classes)]
        if len(class_names) != self.num_classes:
            raise ValueError(f"class_names has {len(class_names)} names for {self.num_classes} classes")
        self.class_names = [str(n) for n in class_names]
        if textured is not None and len(textured) != self.num_classes:
            raise ValueError(f"textured has {len(textured)} flags for {self.num_classes} classes")
        self.textured = None if textured is None else [bool(t) for t in textured]
        self.reset()

    # -- collecting

    def reset(self) -> None:
        """Forget every processed image."""
        self._num_images = 0
        self._num_gts = 0
        self._gt_cls: list[np.ndarray] = []
        self._pred: list[dict[str, np.ndarray]] = []

    @property
    def num_images(self) -> int:
        return self._num_images

    def process(self, gts: Sequence[Mapping], preds: Sequence[Mapping]) -> None:
        """Add a batch of images: ``gts[i]`` and ``preds[i]`` describe the same image."""
        if isinstance(gts, Mapping) or isinstance(preds, Mapping):
            raise TypeError("process takes lists of per-image dicts; wrap a single image as [gt], [pred]")
        gts, preds = list(gts), list(preds)
        if len(gts) != len(preds):
            raise ValueError(f"{len(gts)} ground-truth images but {len(preds)} prediction images; "
                             f"give one (possibly empty) prediction dict per image")
        if not gts:
            return
        base = self._num_images
        C = self.num_classes
        g_obb, g_cls, g_img, p_obb, p_cls, p_score, p_img = [], [], [], [], [], [], []
        for i, (g, p) in enumerate(zip(gts, preds)):
            go, gc, _ = _image_arrays(g, base + i, "gts", C, with_score=False)
            po, pc, ps = _image_arrays(p, base + i, "preds", C, with_score=True)
            g_obb.append(go), g_cls.append(gc), g_img.append(np.full(len(gc), i, np.int64))
            p_obb.append(po), p_cls.append(pc), p_score.append(ps)
            p_img.append(np.full(len(pc), i, np.int64))
        g_obb, g_cls, g_img = np.concatenate(g_obb), np.concatenate(g_cls), np.concatenate(g_img)
        p_obb, p_cls = np.concatenate(p_obb), np.concatenate(p_cls)
        p_score, p_img = np.concatenate(p_score), np.concatenate(p_img)

        best_gt, best_iou, oiou, oiou_raw = self._best_matches(g_obb, g_cls, g_img, p_obb, p_cls,
                                                               p_img, len(gts))
        matched = best_gt >= 0
        dcentre = np.zeros(len(p_cls))
        dtheta = np.zeros(len(p_cls))
        dtheta_raw = np.zeros(len(p_cls))
        if matched.any():
            gm = g_obb[best_gt[matched]]
            dcentre[matched] = np.hypot(*(p_obb[matched, :2] - gm[:, :2]).T)
            dtheta[matched] = geometry.angle_difference(p_obb[matched, 4], gm[:, 4],
                                                        self.periods[p_cls[matched]])
            dtheta_raw[matched] = geometry.angle_difference(p_obb[matched, 4], gm[:, 4])
        self._pred.append({
            "cls": p_cls, "score": p_score,
            "gt": np.where(best_gt >= 0, best_gt + self._num_gts, -1),
            "iou": best_iou, "oiou": oiou, "oiou_raw": oiou_raw,
            "dcentre": dcentre, "dtheta": dtheta, "dtheta_raw": dtheta_raw,
        })
        self._gt_cls.append(g_cls)
        self._num_gts += len(g_cls)
        self._num_images += len(gts)

    def _best_matches(self, g_obb, g_cls, g_img, p_obb, p_cls, p_img, num_images):
        """For each prediction, the ground truth (batch index) of highest IoU among those of its
        class in its image, that IoU and the two OIoUs with it; -1 / 0 where there is none."""
        P = len(p_cls)
        best_gt = np.full(P, -1, np.int64)
        best_iou = np.zeros(P)
        oiou = np.zeros(P)
        oiou_raw = np.zeros(P)
        if P == 0 or len(g_cls) == 0:
            return best_gt, best_iou, oiou, oiou_raw
        # Every (prediction, ground truth) pair sharing image and class, built without a loop:
        # ground truths grouped by key = image * C + class, each prediction paired with its group.
        C = self.num_classes
        g_key = g_img * C + g_cls
        p_key = p_img * C + p_cls
        g_order = np.argsort(g_key, kind="stable")
        counts = np.bincount(g_key, minlength=num_images * C)
        starts = np.cumsum(counts) - counts
        n = counts[p_key]
        pi = np.repeat(np.arange(P), n)
        if pi.size == 0:
            return best_gt, best_iou, oiou, oiou_raw
        within = np.arange(pi.size) - np.repeat(np.cumsum(n) - n, n)
        gj = g_order[starts[p_key][pi] + within]
        ious = np.asarray(geometry.iou_pairs(p_obb[pi], g_obb[gj]), dtype=np.float64).reshape(-1)
        # best per prediction: highest IoU, lowest ground-truth index on a tie
        order = np.lexsort((gj, -ious, pi))
        first = order[np.flatnonzero(np.r_[True, pi[order][1:] != pi[order][:-1]])]
        rows, cols, vals = pi[first], gj[first], ious[first]
        best_gt[rows] = cols
        best_iou[rows] = vals
        theta_p, theta_g = p_obb[rows, 4], g_obb[cols, 4]
        d_sym = geometry.angle_difference(theta_p, theta_g, self.periods[p_cls[rows]])
        d_raw = geometry.angle_difference(theta_p, theta_g, geometry.TWO_PI)
        oiou[rows] = vals * np.maximum(np.cos(d_sym), 0.0)
        oiou_raw[rows] = vals * np.maximum(np.cos(d_raw), 0.0)
        return best_gt, best_iou, oiou, oiou_raw

    # -- computing

    def evaluate(self) -> dict:
        """The result dict described in the module docstring (JSON-serialisable)."""
        C = self.num_classes
        gt_cls = np.concatenate(self._gt_cls) if self._gt_cls else np.zeros(0, np.int64)
        cat = {k: (np.concatenate([b[k] for b in self._pred]) if self._pred else
                   np.zeros(0, np.int64 if k in ("cls", "gt") else np.float64))
               for k in ("cls", "score", "gt", "iou", "oiou", "oiou_raw", "dcentre", "dtheta",
                         "dtheta_raw")}
        num_gt = np.bincount(gt_cls, minlength=C)

        # rank: by class, then descending score, then input order (lexsort is stable)
        order = np.lexsort((-cat["score"], cat["cls"]))
        cls, score, gt = cat["cls"][order], cat["score"][order], cat["gt"][order]
        iou, oi, oi_raw = cat["iou"][order], cat["oiou"][order], cat["oiou_raw"][order]
        candidate = (gt >= 0) & (iou > self.iou_threshold)
        tp = np.zeros(len(order), bool)
        cand_idx = np.flatnonzero(candidate)
        _, first = np.unique(gt[cand_idx], return_index=True)  # earliest claim of each GT wins
        tp[cand_idx[first]] = True

        bounds = np.searchsorted(cls, np.arange(C + 1))
        per_class, curves = [], []
        for c in range(C):
            s = slice(bounds[c], bounds[c + 1])
            per_class.append(self._class_row(c, score[s], tp[s], iou[s], oi[s], oi_raw[s],
                                             int(num_gt[c])))
            curves.append(self._class_curve(score[s], tp[s], int(num_gt[c])))

        groups = self._group_members()
        result_groups = {name: _group_row(per_class, members) for name, members in groups.items()}
        curve_groups = {name: _group_curve(curves, members) for name, members in groups.items()}
        ap_values = [r["ap"] for r in per_class if r["ap"] is not None]
        keep = score >= self.score_threshold
        micro = _metric_row(int(tp[keep].sum()), int(keep.sum()), int(num_gt.sum()),
                            iou[keep & tp], oi[keep & tp], oi_raw[keep & tp])
        micro.pop("ap")
        sel = keep & tp
        dc, dt = cat["dcentre"][order][sel], cat["dtheta"][order][sel]
        dt_raw, tp_cls = cat["dtheta_raw"][order][sel], cls[sel]
        pose = {"global": _pose_row(dc, dt, dt_raw, iou[sel], tp_cls, self.periods),
                "per_class": [_pose_row(dc[tp_cls == c], dt[tp_cls == c], dt_raw[tp_cls == c],
                                        iou[sel][tp_cls == c], tp_cls[tp_cls == c], self.periods)
                              for c in range(C)]}
        return {
            "num_classes": C,
            "num_images": self._num_images,
            "iou_threshold": self.iou_threshold,
            "score_threshold": self.score_threshold,
            "ap_method": self.ap_method,
            "class_names": list(self.class_names),
            "textured": None if self.textured is None else list(self.textured),
            "symmetry": self.symmetry,
            "mAP": float(np.mean(ap_values)) if ap_values else None,
            "per_class": per_class,
            "groups": result_groups,
            "micro": micro,
            "pose": pose,
            "pr_curve": {
                "thresholds": list(PR_THRESHOLDS),
                "per_class": curves,
                "groups": curve_groups,
                "global": curve_groups["global"],
            },
        }

    def _class_row(self, c, score, tp, iou, oiou, oiou_raw, num_gt) -> dict:
        keep = score >= self.score_threshold  # a prefix: scores are descending
        k_tp = tp & keep
        row = {"name": self.class_names[c],
               "textured": None if self.textured is None else self.textured[c],
               "symmetry": 1 if self.symmetry is None else self.symmetry[c]}
        row.update(_metric_row(int(k_tp.sum()), int(keep.sum()), num_gt,
                               iou[k_tp], oiou[k_tp], oiou_raw[k_tp]))
        if num_gt > 0:
            cum_tp = np.cumsum(tp)
            ranks = np.arange(1, len(tp) + 1)
            row["ap"] = average_precision(cum_tp / num_gt, cum_tp / ranks, self.ap_method)
        return row

    def _class_curve(self, score, tp, num_gt) -> dict:
        thresholds = np.asarray(PR_THRESHOLDS)
        # scores are descending, so "score >= t" keeps the first n_t predictions
        n_t = np.searchsorted(-score, -thresholds, side="right")
        tp_t = np.concatenate([[0], np.cumsum(tp)])[n_t]
        p, r, _ = precision_recall_f(tp_t, n_t, np.full(len(n_t), num_gt))
        return {"precision": _floats(p), "recall": _floats(r),
                "tp": [int(x) for x in tp_t], "num_pred": [int(x) for x in n_t], "num_gt": num_gt}

    def _group_members(self) -> dict[str, list[int]]:
        groups = {}
        if self.textured is not None:
            groups["Untextured"] = [c for c in range(self.num_classes) if not self.textured[c]]
            groups["Textured"] = [c for c in range(self.num_classes) if self.textured[c]]
        groups["global"] = list(range(self.num_classes))
        return groups


def _floats(values) -> list:
    """Float array -> list of Python floats, ``nan`` -> ``None``."""
    return [None if np.isnan(v) else float(v) for v in np.asarray(values, dtype=np.float64)]


def _metric_row(tp, num_pred, num_gt, tp_iou, tp_oiou, tp_oiou_raw) -> dict:
    precision, recall, fscore = (_floats(x)[0] for x in precision_recall_f([tp], [num_pred], [num_gt]))
    if tp > 0:
        means = [float(np.mean(x)) for x in (tp_iou, tp_oiou, tp_oiou_raw)]
    else:
        means = [0.0 if num_gt > 0 else None] * 3
    return {"precision": precision, "recall": recall, "fscore": fscore,
            "iou": means[0], "oiou": means[1], "oiou_raw": means[2],
            "ap": 0.0 if num_gt > 0 else None,
            "tp": tp, "fp": num_pred - tp, "num_gt": num_gt, "num_pred": num_pred}


def _pose_row(dcentre, dtheta, dtheta_raw, iou, cls, periods) -> dict:
    """Pose errors of true positives (those at or above the score threshold): how far the
    predicted pose is from its ground truth, where a robot needs it exact.

    ``flip_rate``: the fraction whose heading is more than 90 degrees off modulo the class period
    (only a part of symmetry order 1 can flip: its period is a full turn); ``flip_rate_raw``: the
    same on the full turn; ``median_heading_deg`` (modulo the period; round parts left out),
    ``p90_heading_deg``, ``median_centre_px``, ``p90_centre_px``, ``mean_iou``; ``tp``: how many.
    """
    n = int(len(dcentre))
    if n == 0:
        return {"tp": 0, "flip_rate": None, "flip_rate_raw": None, "median_heading_deg": None,
                "p90_heading_deg": None, "median_centre_px": None, "p90_centre_px": None,
                "mean_iou": None}
    angled = periods[cls] > 0
    heading = np.degrees(dtheta[angled])
    return {"tp": n,
            "flip_rate": float(np.mean(dtheta > np.pi / 2)),
            "flip_rate_raw": float(np.mean(dtheta_raw > np.pi / 2)),
            "median_heading_deg": float(np.median(heading)) if len(heading) else None,
            "p90_heading_deg": float(np.percentile(heading, 90)) if len(heading) else None,
            "median_centre_px": float(np.median(dcentre)),
            "p90_centre_px": float(np.percentile(dcentre, 90)),
            "mean_iou": float(np.mean(iou))}


def _mean_defined(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _group_row(per_class: list[dict], members: list[int]) -> dict:
    row = {m: _mean_defined(per_class[c][m] for c in members) for m in METRICS}
    row.update({k: int(sum(per_class[c][k] for c in members)) for k in COUNTS})
    row["classes"] = [per_class[c]["name"] for c in members]
    row["num_classes_evaluated"] = sum(per_class[c]["num_gt"] > 0 for c in members)
    return row


def _group_curve(curves: list[dict], members: list[int]) -> dict:
    out = {}
    for key in ("precision", "recall"):
        out[key] = [_mean_defined(curves[c][key][t] for c in members)
                    for t in range(len(PR_THRESHOLDS))]
    out["num_pred"] = [int(sum(curves[c]["num_pred"][t] for c in members))
                       for t in range(len(PR_THRESHOLDS))]
    return out


def evaluate(gts: Sequence[Mapping], preds: Sequence[Mapping], num_classes: int,
             iou_threshold: float = 0.5, score_threshold: float = 0.0,
             symmetry: Sequence[int] | None = None, ap_method: str = "voc_all_point",
             class_names: Sequence[str] | None = None,
             textured: Sequence[bool] | None = None) -> dict:
    """Evaluate oriented predictions against ground truth with the paper's protocol.

    :param gts: one dict per image: ``"obb"`` ``(N, 5)`` float (cx, cy, w, h, theta; pixels,
        radians), ``"cls"`` ``(N,)`` int in ``0..num_classes-1``.
    :param preds: one dict per image, aligned with ``gts``: ``"obb"``, ``"cls"`` as above and
        ``"score"`` ``(N,)`` float (confidence, higher is surer).
    :param num_classes: size of the class table.
    :param iou_threshold: a prediction is a TP when its IoU with its best ground truth is
        strictly greater than this (0.5, the paper's) and that ground truth is still unmatched.
    :param score_threshold: precision, recall, F-score, IoU and OIoU use the predictions whose
        score is ``>=`` this; AP always uses them all.
    :param symmetry: symmetry order per class (1, 2, 4; 0 = round), for ``oiou``; ``None`` = 1.
    :param ap_method: ``"voc_all_point"`` (default) or ``"voc07"`` (11-point).
    :param class_names: names for the rows (default ``class0``, ``class1``, ...).
    :param textured: a flag per class; when given, ``groups`` gains ``Untextured``/``Textured``.
    :returns: dict with ``per_class`` (a list indexed by class id of dicts with ``name``,
        ``textured``, ``symmetry``, ``precision``, ``recall``, ``fscore``, ``iou``, ``oiou``,
        ``oiou_raw``, ``ap``, ``tp``, ``fp``, ``num_gt``, ``num_pred``), ``mAP``, ``groups``
        (``global`` always), ``micro``, ``pr_curve`` and the parameters used. Undefined values
        are ``None``; the rules for empty cases (no ground truth, no predictions) are in the
        module docstring: a class with neither counts nowhere, a class with predictions but no
        ground truth has precision 0 and no AP (excluded from mAP), and ``mAP`` is the mean AP
        over the classes that have ground truth.
    """
    ev = OBBEvaluator(num_classes, iou_threshold=iou_threshold, score_threshold=score_threshold,
                      symmetry=symmetry, ap_method=ap_method, class_names=class_names,
                      textured=textured)
    ev.process(gts, preds)
    return ev.evaluate()


def best_score_threshold(result: Mapping) -> dict | None:
    """The confidence threshold of the precision/recall grid (0.00, 0.05, ..., 1.00) that
    maximises the pooled F-score of ``result`` (an :func:`evaluate` result).

    Pooled (micro) over the classes: ``F(t) = 2 TP(t) / (num_pred(t) + num_gt)``, the F-score of
    the boxes a user keeps with ``score >= t``. Of a run of thresholds with the same F-score,
    the middle one wins: the farthest from both the lowest right and the highest wrong score. ``loop train`` stores it in the checkpoint, and
    ``loop predict`` uses it as its default ``score_threshold``.

    :returns: ``{"score_threshold", "fscore", "precision", "recall"}``, or ``None`` when the
        result has no ground truth or no true positive at any threshold (no threshold is better
        than another then).
    """
    curves = result["pr_curve"]["per_class"]
    num_gt = sum(c["num_gt"] for c in curves)
    if not num_gt:
        return None
    thresholds = result["pr_curve"]["thresholds"]
    tp = np.sum([c["tp"] for c in curves], axis=0).astype(float)
    num_pred = np.sum([c["num_pred"] for c in curves], axis=0).astype(float)
    fscore = 2.0 * tp / (num_pred + num_gt)
    if not fscore.max() > 0:
        return None
    tied = np.flatnonzero(fscore >= fscore.max() - 1e-12)
    run = np.split(tied, np.flatnonzero(np.diff(tied) > 1) + 1)[0]  # the first run of the best
    best = int(run[(len(run) - 1) // 2])
    return {"score_threshold": float(thresholds[best]), "fscore": float(fscore[best]),
            "precision": float(tp[best] / num_pred[best]) if num_pred[best] else 0.0,
            "recall": float(tp[best] / num_gt)}
