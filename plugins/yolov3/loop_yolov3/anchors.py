"""Anchor boxes from k-means on the training boxes' sizes, with the IoU distance (pure numpy).

All sizes are ``(w, h)`` pairs in one pixel unit (the network input's pixels when they become a
model's anchors). The distance between a box and a centroid is ``1 - IoU`` of the two boxes placed
at a common centre, so large and small boxes weigh alike (the Euclidean distance would let the
large ones dominate).
"""

from __future__ import annotations

import numpy as np


def wh_iou(wh_a: np.ndarray, wh_b: np.ndarray) -> np.ndarray:
    """IoU of boxes that share their centre, from their sizes alone.

    :param wh_a: ``(N, 2)`` widths and heights, > 0.
    :param wh_b: ``(K, 2)`` widths and heights, > 0.
    :return: ``(N, K)`` IoU in ``[0, 1]``.
    """
    a = np.asarray(wh_a, dtype=np.float64)[:, None, :]
    b = np.asarray(wh_b, dtype=np.float64)[None, :, :]
    inter = np.minimum(a[..., 0], b[..., 0]) * np.minimum(a[..., 1], b[..., 1])
    union = a[..., 0] * a[..., 1] + b[..., 0] * b[..., 1] - inter
    return inter / union


def _check_wh(wh: np.ndarray) -> np.ndarray:
    wh = np.asarray(wh, dtype=np.float64)
    if wh.ndim != 2 or wh.shape[1] != 2:
        raise ValueError(f"box sizes must be an (N, 2) array of (w, h), got shape {wh.shape}")
    if not np.all(np.isfinite(wh)) or np.any(wh <= 0):
        bad = int(np.flatnonzero(~(np.isfinite(wh).all(1) & (wh > 0).all(1)))[0])
        raise ValueError(f"box sizes must be finite and > 0; row {bad} is {wh[bad].tolist()}: "
                         "drop degenerate boxes before fitting anchors")
    return wh


def kmeans_anchors(wh: np.ndarray, k: int, iters: int = 300, seed: int = 0) -> np.ndarray:
    """``k`` anchor sizes that cluster ``wh`` under the distance ``1 - IoU`` (k-means++ start).

    :param wh: ``(N, 2)`` box sizes ``(w, h)``, ``N >= k``.
    :param k: number of anchors.
    :param iters: most Lloyd iterations (stops early when the assignment no longer changes).
    :param seed: seed of the k-means++ initialisation (same inputs and seed, same anchors).
    :return: ``(k, 2)`` float64 anchors, sorted by area (smallest first). A cluster that empties
        is re-seeded at the box worst served by the current anchors.
    """
    wh = _check_wh(wh)
    n = len(wh)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if n < k:
        raise ValueError(f"k-means needs at least k={k} boxes, got {n}: give more training boxes "
                         f"or fewer anchors (anchors_per_scale x number of strides)")
    rng = np.random.default_rng(seed)
    centroids = [wh[rng.integers(n)]]
    for _ in range(1, k):  # k-means++: next centre drawn with probability ~ distance^2
        d = 1.0 - wh_iou(wh, np.asarray(centroids)).max(1)
        total = float((d ** 2).sum())
        idx = int(rng.choice(n, p=d ** 2 / total)) if total > 0 else int(rng.integers(n))
        centroids.append(wh[idx])
    centroids = np.asarray(centroids, dtype=np.float64)
    assign = np.full(n, -1)
    for _ in range(iters):
        iou = wh_iou(wh, centroids)
        new = iou.argmax(1)
        if np.array_equal(new, assign):
            break
        assign = new
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros((k, 2))
        np.add.at(sums, assign, wh)
        filled = counts > 0
        centroids[filled] = sums[filled] / counts[filled, None]
        for j in np.flatnonzero(~filled):  # empty cluster: restart at the worst-served box
            worst = int(iou.max(1).argmin())
            centroids[j] = wh[worst]
            iou[worst] = 1.0
    order = np.argsort(centroids.prod(1), kind="stable")
    return centroids[order]


def mean_best_iou(wh: np.ndarray, anchors: np.ndarray) -> float:
    """Mean over the boxes of their best IoU with an anchor: how well ``anchors`` fit ``wh``."""
    return float(wh_iou(_check_wh(wh), np.asarray(anchors, dtype=np.float64)).max(1).mean())
