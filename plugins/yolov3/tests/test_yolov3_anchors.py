"""k-means anchors (pure numpy): known clusters, determinism, errors."""

import numpy as np
import pytest

from loop_yolov3.anchors import kmeans_anchors, mean_best_iou, wh_iou


def test_wh_iou_known_values():
    iou = wh_iou(np.array([[10.0, 10.0], [20.0, 10.0]]), np.array([[10.0, 10.0], [10.0, 20.0]]))
    # identical boxes -> 1; 20x10 vs 10x20 centred: inter 10x10=100, union 200+200-100
    np.testing.assert_allclose(iou, [[1.0, 0.5], [0.5, 100 / 300]])


def test_kmeans_recovers_known_clusters():
    rng = np.random.default_rng(1)
    centres = np.array([[12.0, 24.0], [60.0, 55.0], [140.0, 40.0]])
    wh = np.concatenate([c * rng.uniform(0.93, 1.07, (200, 2)) for c in centres])
    anchors = kmeans_anchors(wh, 3, seed=0)
    assert anchors.shape == (3, 2)
    np.testing.assert_allclose(anchors, centres, rtol=0.05)  # sorted by area, like centres
    assert mean_best_iou(wh, anchors) > 0.85


def test_kmeans_sorted_deterministic_and_better_than_one_cluster():
    rng = np.random.default_rng(2)
    wh = rng.uniform(5, 200, (300, 2))
    a = kmeans_anchors(wh, 6, seed=3)
    np.testing.assert_array_equal(a, kmeans_anchors(wh, 6, seed=3))
    assert np.all(np.diff(a.prod(1)) >= 0)
    assert mean_best_iou(wh, a) > mean_best_iou(wh, kmeans_anchors(wh, 1))


def test_kmeans_errors_name_the_problem():
    with pytest.raises(ValueError, match="at least k=4 boxes"):
        kmeans_anchors(np.ones((3, 2)), 4)
    with pytest.raises(ValueError, match="row 1"):
        kmeans_anchors(np.array([[1.0, 2.0], [0.0, 3.0]]), 1)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        kmeans_anchors(np.ones((5, 3)), 2)
