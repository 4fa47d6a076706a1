"""loop_core.box_stage.crops: a box's crop, a box as deltas from another, the start boxes the
stage learns from."""

import cv2
import numpy as np
import pytest

from loop_core.box_stage.crops import (CROP_H, CROP_W, JITTER, JITTER_SCALES, LENGTH_MARGIN,
                                       MAX_STEP, MIRROR_SIGNS, WIDTH_MARGIN, crop_extent,
                                       crop_matrices, crops, decode, encode, jitter)
from loop_core.geometry import corners_to_obb, iou_matrix, obb_to_corners, signed_angle_difference


def half_turn_difference(a, b):
    return signed_angle_difference(a, b, np.pi)


def random_boxes(rng, n=200):
    return np.stack([rng.uniform(50, 550, n), rng.uniform(50, 400, n), rng.uniform(20, 300, n),
                     rng.uniform(8, 120, n), rng.uniform(-4, 4, n)], axis=1)


def test_decode_inverts_encode_within_a_step_and_keeps_the_heading_s_end():
    rng = np.random.default_rng(0)
    target = random_boxes(rng)
    start = target.copy()
    start[:, :2] += rng.normal(0, 3, (len(target), 2))
    start[:, 2:4] *= np.exp(rng.normal(0, 0.1, (len(target), 2)))
    start[:, 4] += rng.normal(0, 0.1, len(target)) + np.where(rng.random(len(target)) < 0.5,
                                                              np.pi, 0)  # either end
    deltas = encode(start, target)
    assert np.all(np.abs(deltas[:, 4]) <= np.pi / 2)
    back = decode(start, deltas)
    np.testing.assert_allclose(back[:, :4], target[:, :4], atol=1e-9)
    # the same rectangle as the target, its heading within a quarter turn of the start's
    np.testing.assert_allclose(half_turn_difference(back[:, 4], target[:, 4]), 0, atol=1e-9)
    assert np.all(np.abs(half_turn_difference(back[:, 4], start[:, 4]) - (back[:, 4] - start[:, 4]))
                  < 1e-9)
    assert np.allclose(np.diag(iou_matrix(back, target)), 1.0, atol=1e-6)


def test_decode_clips_each_step():
    start = np.array([[100.0, 100, 80, 20, 0.3]])
    far = decode(start, np.array([[9.0, -9, 9, -9, 9]]))
    np.testing.assert_allclose(encode(start, far)[0], MAX_STEP * [1, -1, 1, -1, 1], atol=1e-12)


def test_the_crop_is_the_box_s_frame_with_its_margins():
    """A filled box drawn on black and cropped at itself fills the crop's middle
    ``1 / LENGTH_MARGIN`` along and ``1 / WIDTH_MARGIN`` across, whatever its heading."""
    for theta in (0.0, 0.7, 2.0, -2.9):
        box = np.array([[320.0, 240, 200, 40, theta]])
        image = np.zeros((480, 640, 3), np.uint8)
        cv2.fillPoly(image, [np.round(obb_to_corners(box)[0]).astype(np.int32)], (255, 255, 255))
        crop = crops(image, box)[0, :, :, 0].astype(float) / 255
        assert crop.shape == (CROP_H, CROP_W)
        lit = crop > 0.5
        cols, rows = np.flatnonzero(lit.any(axis=0)), np.flatnonzero(lit.any(axis=1))
        assert cols[-1] - cols[0] + 1 == pytest.approx(CROP_W / LENGTH_MARGIN, abs=2)
        assert rows[-1] - rows[0] + 1 == pytest.approx(CROP_H / WIDTH_MARGIN, abs=2)
        assert (cols[0] + cols[-1]) / 2 == pytest.approx((CROP_W - 1) / 2, abs=1)
        assert (rows[0] + rows[-1]) / 2 == pytest.approx((CROP_H - 1) / 2, abs=1)
    thin = np.array([[0.0, 0, 300, 10, 0]])  # a thin part: the crop is wider than its margin
    assert crop_extent(thin)[0, 1] == pytest.approx(0.4 * 300)


def test_the_crop_maps_its_centre_to_the_box_s():
    box = np.array([[123.4, 56.7, 90, 30, 1.1]])
    m = crop_matrices(box)[0]
    centre = m @ np.array([(CROP_W - 1) / 2, (CROP_H - 1) / 2, 1.0])
    np.testing.assert_allclose(centre, box[0, :2], atol=1e-9)
    along = m[:, 0] * CROP_W  # the crop's x axis runs along the heading, its whole extent
    np.testing.assert_allclose(along, crop_extent(box)[0, 0] * np.array([np.cos(1.1), np.sin(1.1)]))


def reflect_across_normal(start: np.ndarray) -> np.ndarray:
    """The 2x3 affine map reflecting the image across the line through the start box's centre
    that is normal to its heading (what mirrors its crop left-right)."""
    c, s = np.cos(start[4]), np.sin(start[4])
    u = np.array([c, s])
    linear = np.eye(2) - 2 * np.outer(u, u)
    return np.concatenate([linear, (start[:2] - linear @ start[:2])[:, None]], axis=1)


def test_mirror_signs_match_a_mirrored_image():
    """The crop of the image reflected across the start's normal is the crop mirrored
    left-right, and a box reflected so has the deltas times ``MIRROR_SIGNS["x"]``."""
    rng = np.random.default_rng(1)
    image = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
    start = np.array([300.0, 220, 160, 50, 0.6])
    m = reflect_across_normal(start)
    mirrored = cv2.warpAffine(image, m, (640, 480), flags=cv2.INTER_LINEAR)  # m is its own inverse
    a = crops(image, start[None])[0].astype(float)
    b = crops(mirrored, start[None])[0].astype(float)
    assert np.abs(a[:, ::-1] - b)[8:-8, 8:-8].mean() < 2.0  # interpolation only
    target = np.array([[310.0, 215, 170, 44, 0.7]])
    corners = obb_to_corners(target)[0] @ m[:, :2].T + m[:, 2]
    reflected = corners_to_obb(corners[::-1][None])  # a reflection reverses the corners' order
    np.testing.assert_allclose(encode(start[None], reflected)[0],
                               encode(start[None], target)[0] * MIRROR_SIGNS["x"], atol=1e-9)


def test_jitter_spreads_the_starts_as_specified():
    rng = np.random.default_rng(2)
    truth = np.tile([[300.0, 200, 200, 40, 0.5]], (20000, 1))
    starts = jitter(truth, rng)
    d = encode(starts, truth)  # the deltas back from each start
    turned = np.abs(half_turn_difference(starts[:, 4], truth[:, 4]) - (starts[:, 4] - truth[:, 4]))
    assert 0.45 < np.mean(turned > 1) < 0.55  # half of them point the other way
    spread = np.sqrt(np.mean(np.square(JITTER_SCALES)))
    assert np.std(d[:, 4]) == pytest.approx(JITTER["theta"] * spread, rel=0.05)
    assert np.mean(-d[:, 3]) == pytest.approx(JITTER["log_h_mean"], abs=0.01)
    assert np.std(d[:, 2]) == pytest.approx(JITTER["log_w"] * spread, rel=0.05)
