"""Test-time views: the detector run on turned and mirrored copies of a frame, its oriented
boxes mapped back and fused (``wrapper.views``, docs/codec.md "Views of one frame").

A detector trained on few frames places its boxes loosely, and each view of the frame misplaces
them differently: the score-weighted mean of the boxes that the views agree on is closer to the
part than any one of them (the weighted box fusion of Solovyev et al., 2021, on oriented boxes).
On the Rokey photographs of a table LOOP never saw, the frame and its three turns lift the
detector's mAP from 0.55 to 0.68 (BENCHMARKS.md).

Every view is exact on the pixel grid (a quarter turn or a mirror: no resampling), so an OBB
maps back without loss. Pure functions over arrays; the angle convention is
:mod:`loop_core.geometry`'s.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from loop_core.geometry import iou_matrix, normalize_angle

#: The views a frame can be seen in besides itself. A quarter turn is what the detector was
#: trained on (every training sample is turned at random); a mirror shows a part's mirror image
#: (a printed part's text reversed), so a mirrored view is only for parts that look alike both ways.
VIEW_NAMES = ("rot90", "rot180", "rot270", "hflip", "vflip")

_CV2_TURN = {"rot90": cv2.ROTATE_90_CLOCKWISE, "rot180": cv2.ROTATE_180,
             "rot270": cv2.ROTATE_90_COUNTERCLOCKWISE}


def check_views(views: Sequence[str]) -> tuple[str, ...]:
    """``views`` as a tuple of known, distinct names (``ValueError`` naming the wrong one)."""
    names = tuple(str(v) for v in (views or ()))
    for name in names:
        if name not in VIEW_NAMES:
            raise ValueError(f"wrapper.views: unknown view {name!r}; the views are "
                             f"{', '.join(VIEW_NAMES)} (the frame itself is always seen)")
    if len(set(names)) != len(names):
        raise ValueError(f"wrapper.views names a view twice: {list(names)}")
    return names


def view_size(name: str, height: int, width: int) -> tuple[int, int]:
    """``(H, W)`` of a ``height x width`` frame seen in view ``name``: a quarter turn swaps them
    (:func:`view_image`)."""
    return (width, height) if name in ("rot90", "rot270") else (height, width)


def view_image(image: np.ndarray, name: str) -> np.ndarray:
    """The frame ``(H, W, ...)`` seen in view ``name`` (a quarter turn gives ``(W, H, ...)``);
    ``rot90`` turns it clockwise on screen."""
    if name in _CV2_TURN:
        return cv2.rotate(image, _CV2_TURN[name])
    if name == "hflip":
        return np.ascontiguousarray(image[:, ::-1])
    if name == "vflip":
        return np.ascontiguousarray(image[::-1])
    raise ValueError(f"unknown view {name!r}")


def obbs_from_view(obb: np.ndarray, name: str, width: int, height: int) -> np.ndarray:
    """OBBs ``(N, 5)`` found in view ``name`` of a ``width x height`` frame, in the frame's own
    pixels (continuous coordinates: pixel ``i`` spans ``[i, i + 1)``); the heading is carried."""
    o = np.array(obb, dtype=np.float64).reshape(-1, 5)
    x, y, theta = o[:, 0].copy(), o[:, 1].copy(), o[:, 4]
    if name == "rot90":      # view (x', y') = (H - y, x)
        o[:, 0], o[:, 1], o[:, 4] = y, height - x, theta - 0.5 * np.pi
    elif name == "rot180":   # (W - x, H - y)
        o[:, 0], o[:, 1], o[:, 4] = width - x, height - y, theta + np.pi
    elif name == "rot270":   # (y, W - x)
        o[:, 0], o[:, 1], o[:, 4] = width - y, x, theta + 0.5 * np.pi
    elif name == "hflip":    # (W - x, y): a direction (c, s) becomes (-c, s)
        o[:, 0], o[:, 4] = width - x, np.pi - theta
    elif name == "vflip":    # (x, H - y): (c, s) becomes (c, -s)
        o[:, 1], o[:, 4] = height - y, -theta
    else:
        raise ValueError(f"unknown view {name!r}")
    o[:, 4] = normalize_angle(o[:, 4])
    return o


def fuse_views(preds: Sequence[dict], periods: np.ndarray, iou_threshold: float = 0.4) -> dict:
    """One frame's predictions from several views, in the frame's pixels, fused into one.

    Greedy by score: the surest detection left takes, from every other view, the detection of
    its part that overlaps it most (OBB IoU above ``iou_threshold``); the fused box is the
    members' score-weighted mean centre, size and axis (each member's axis within a quarter
    turn of the keeper's, its sides swapped where it is a quarter turn off), with the keeper's
    heading; its score is the members' summed score over the number of views (a part that one
    view alone finds keeps a share of its score).

    :param preds: one dict per view with ``"obb"`` ``(N_v, 5)``, ``"cls"`` ``(N_v,)`` int,
        ``"score"`` ``(N_v,)``.
    :param periods: ``(C,)`` each class's symmetry period in radians (0: a round part, whose
        angle is the keeper's).
    :returns: ``{"obb": (K, 5), "cls": (K,), "score": (K,)}`` by descending score.
    """
    views = len(preds)
    obb = np.concatenate([np.asarray(p["obb"], np.float64).reshape(-1, 5) for p in preds])
    cls = np.concatenate([np.asarray(p["cls"], np.int64).reshape(-1) for p in preds])
    score = np.concatenate([np.asarray(p["score"], np.float64).reshape(-1) for p in preds])
    source = np.concatenate([np.full(len(np.asarray(p["score"]).reshape(-1)), v)
                             for v, p in enumerate(preds)]).astype(np.int64)
    if len(score) == 0:
        return {"obb": np.zeros((0, 5)), "cls": np.zeros(0, np.int64), "score": np.zeros(0)}
    iou = iou_matrix(obb, obb)
    same = (cls[:, None] == cls[None, :]) & (source[:, None] != source[None, :])
    iou = np.where(same, iou, 0.0)
    used = np.zeros(len(score), dtype=bool)
    out_obb, out_cls, out_score = [], [], []
    for i in np.argsort(-score, kind="stable"):
        if used[i]:
            continue
        used[i] = True
        members = [i]
        for v in range(views):
            if v == source[i]:
                continue
            cand = np.flatnonzero((source == v) & ~used & (iou[i] > iou_threshold))
            if len(cand):
                j = cand[np.argmax(iou[i, cand])]
                used[j] = True
                members.append(j)
        out_obb.append(_mean_box(obb[members], score[members], periods[cls[i]] > 0))
        out_cls.append(cls[i])
        out_score.append(score[members].sum() / views)
    order = np.argsort(-np.asarray(out_score), kind="stable")
    return {"obb": np.asarray(out_obb)[order], "cls": np.asarray(out_cls, np.int64)[order],
            "score": np.asarray(out_score)[order]}


def _mean_box(boxes: np.ndarray, weights: np.ndarray, oriented: bool) -> np.ndarray:
    """Weighted mean of OBBs ``(M, 5)`` of one part, the first the keeper (its heading kept)."""
    keeper = boxes[0]
    b = boxes.copy()
    d = np.mod(b[:, 4] - keeper[4] + 0.5 * np.pi, np.pi) - 0.5 * np.pi   # axis offset, (-pi/2, pi/2]
    quarter = np.abs(d) > 0.25 * np.pi
    b[quarter, 2], b[quarter, 3] = boxes[quarter, 3], boxes[quarter, 2]
    d[quarter] -= np.sign(d[quarter]) * 0.5 * np.pi
    w = weights / weights.sum()
    out = keeper.copy()
    out[:4] = w @ b[:, :4]
    out[4] = normalize_angle(keeper[4] + (w @ d if oriented else 0.0))
    return out
