"""An evaluate() result made by hand, for the tests of what LOOP computes from one (the score
threshold of tests/test_evaluation.py and tests/test_train.py)."""

from __future__ import annotations

import numpy as np


def one_image_result(gt_scores_tp, fp_scores):
    """An evaluate() result: one image, one class; a TP per score in ``gt_scores_tp``, an FP per
    score in ``fp_scores``."""
    from loop_core.evaluation import evaluate

    n = len(gt_scores_tp)
    gts = [{"obb": np.array([[20.0 + 40 * i, 20, 20, 10, 0] for i in range(n)]),
            "cls": np.zeros(n, int)}]
    obb = [[20.0 + 40 * i, 20, 20, 10, 0] for i in range(n)]
    obb += [[20.0 + 40 * i, 200, 20, 10, 0] for i in range(len(fp_scores))]  # on nothing: FPs
    preds = [{"obb": np.array(obb), "cls": np.zeros(len(obb), int),
              "score": np.array(list(gt_scores_tp) + list(fp_scores))}]
    return evaluate(gts, preds, 1)
