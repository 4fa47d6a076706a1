"""loop_core.box_stage.learn: the stage learns from labels alone, and moves boxes onto parts it
was never shown."""

import types

import cv2
import numpy as np
import pytest

from loop_core.box_stage.crops import jitter
from loop_core.box_stage.learn import (AUTO_SAMPLES, FRAMES_PER_STEP, PARTS_PER_FRAME,
                                       LearnConfig, frame_weights, learn_box_net,
                                       resolve_samples, training_parts)
from loop_core.box_stage.stage import BoxStage
from loop_core.geometry import iou_matrix, obb_to_corners


def test_samples_scale_with_the_parts_within_bounds():
    step = FRAMES_PER_STEP * PARTS_PER_FRAME
    assert resolve_samples("auto", 10) == AUTO_SAMPLES[0] // step * step
    assert resolve_samples("auto", 10 ** 6) == AUTO_SAMPLES[1] // step * step
    assert resolve_samples("auto", 2000) == 32000
    assert resolve_samples(100, 5) == 2 * step  # whole steps, the nearest
    assert resolve_samples(1, 5) == step  # at least one


def test_frames_are_drawn_by_scene_in_equal_shares():
    usable = [np.arange(2), np.arange(1), np.zeros(0, int), np.arange(3)]
    np.testing.assert_allclose(frame_weights([0, 0, 0, 1], usable, balance=True),
                               [0.25, 0.25, 0, 0.5])
    np.testing.assert_allclose(frame_weights([0, 0, 0, 1], usable, balance=False),
                               [1 / 3, 1 / 3, 0, 1 / 3])
    with pytest.raises(ValueError, match="no labelled part"):
        frame_weights([0], [np.zeros(0, int)], balance=True)
    tiny = types.SimpleNamespace(obb=np.array([[5.0, 5, 3, 10, 0], [5.0, 5, 30, 10, 0]]),
                                 cls=np.array([0, 0]))
    assert training_parts([tiny])[0].tolist() == [1]


def scene(rng, n, size=(240, 320)):
    """``n`` frames of one or two bright bars on a textured table, as (frame, image) pairs: a
    reddish bar is class 0, a bluish one class 1."""
    out = []
    for _ in range(n):
        image = cv2.GaussianBlur(rng.integers(0, 120, (*size, 3), dtype=np.uint8), (0, 0), 2)
        boxes, classes = [], []
        for _ in range(rng.integers(1, 3)):
            w = rng.uniform(60, 130)
            box = [rng.uniform(80, size[1] - 80), rng.uniform(60, size[0] - 60), w,
                   w / rng.uniform(2.5, 4), rng.uniform(0, 2 * np.pi)]
            boxes.append(box)
            classes.append(int(rng.integers(2)))
            colour = (90, 120, 240) if classes[-1] == 0 else (240, 120, 90)  # BGR
            cv2.fillPoly(image, [np.round(obb_to_corners(np.array([box]))[0]).astype(np.int32)],
                         colour)
        obb = np.array(boxes)
        out.append((types.SimpleNamespace(obb=obb, cls=np.array(classes, np.int64)), image))
    return out


def test_the_stage_learns_to_move_boxes_onto_parts_of_another_table():
    """Learnt from the labels of one set of frames, the stage moves jittered boxes of parts on
    frames it never saw closer to them than the jittered starts were, and its class head
    tells their classes apart."""
    rng = np.random.default_rng(0)
    seen, unseen = scene(rng, 16), scene(rng, 12)
    images = {id(f): im for f, im in seen}
    said = []
    net, record = learn_box_net([f for f, _ in seen], [0] * len(seen), lambda f: images[id(f)],
                                LearnConfig(samples=1920), seed=0, log=said.append,
                                progress=False, num_classes=2)
    assert record["samples"] == 1920 and record["steps"] == 30 and record["parts"] > 16
    assert said and said[0].startswith("box stage: learnt from")
    stage = BoxStage(net)
    before, after, right, wrong = [], [], [], []
    for frame, image in unseen:
        start = jitter(frame.obb, rng)
        before += list(np.diag(iou_matrix(start, frame.obb)))
        moved, p = stage.refine(image, start, frame.cls)
        after += list(np.diag(iou_matrix(moved, frame.obb)))
        right += list(p)
        wrong += list(stage.refine(image, start, 1 - frame.cls)[1])
    assert np.mean(after) > np.mean(before) + 0.08, (np.mean(before), np.mean(after))
    assert np.mean(right) > 0.7 and np.mean(wrong) < 0.3, (np.mean(right), np.mean(wrong))
