"""The validation frames on tables the model never saw: a score threshold for a new table.

A user's validation frames come from the training videos, so the threshold that maximises their
F-score is the threshold of the training tables. On another table a model scores its parts
lower, and that threshold leaves most of them out. Here each validation frame's whole parts are
moved onto new tables (``loop_core.augment.on_table``: the training's own cut, tables and
light, each view with a seed of its own, so the same views every time) and the model's F-best
threshold on those views is the one ``loop predict`` uses (``train.threshold: other_tables``).

Pure over arrays: the views are ``(image BGR uint8 (H, W, 3), obb (N, 5) px, cls (N,))``.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from loop_core.augment import AugmentConfig, mask_cutter, on_table
from loop_core.data.model import Dataset

#: views per validation frame, each on its own new table
VIEWS_PER_FRAME = 2
#: the parts moved must be whole (an occluded one would carry its occluder along)
WHOLE = 0.95


def moved_views(dataset: Dataset, items: Sequence[tuple[int, int]], augment: AugmentConfig,
                read_image: Callable, seed: int = 0, views: int = VIEWS_PER_FRAME) -> list[tuple]:
    """``views`` views per frame ``items`` (``(scene index, frame index)``): its whole parts on
    new tables of the kinds ``augment.background_tables``, cut as ``augment.cut`` says, with the
    room's light (``augment.table_light``, at least half the views), seeded by
    ``(seed, frame, view)``. Frames without a whole part give no view."""
    out = []
    light = max(0.5, float(augment.table_light))
    for k, (si, fi) in enumerate(items):
        frame = dataset.scenes[si].frames[fi].visible(WHOLE)
        if len(frame.obb) == 0:
            continue
        image = read_image(dataset.image_path(frame))
        cut = mask_cutter(image, frame.obb, {}) if augment.cut == "mask" else None
        for v in range(views):
            rng = np.random.default_rng([int(seed), 7919, k, v])
            view = on_table(image, frame.obb, frame.cls, rng, augment.background_tables,
                            augment.background_px_per_mm, cut, light)
            if len(view[1]):
                out.append(view)
    return out


def scored_views(predict: Callable, views: list[tuple], num_classes: int, symmetry,
                 class_names=None) -> dict:
    """:func:`score_views` of ``predict(list of images) -> list of predictions`` on ``views``."""
    return score_views(predict([v[0] for v in views]), views, num_classes, symmetry, class_names)


def score_views(preds: list[dict], views: list[tuple], num_classes: int, symmetry,
                class_names=None) -> dict:
    """:func:`loop_core.evaluation.evaluate` of ``preds`` (one per view) against ``views``'
    boxes."""
    from loop_core.evaluation import evaluate

    gts = [{"obb": v[1], "cls": v[2]} for v in views]
    return evaluate(gts, preds, num_classes, symmetry=symmetry, class_names=class_names)
