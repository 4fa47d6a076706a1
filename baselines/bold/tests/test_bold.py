"""The BOLD baseline: descriptor geometry, pose recovery of an untextured part, plugin."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from loop_bold import plugin
from loop_bold.baseline import CONFIG, build_bold
from loop_bold.descriptor import angle_histogram, bold_descriptors, pair_angles, signed_angle
from loop_bold.extractor import BoldExtractor, orient_segments
from loop_core.geometry import angle_difference
from loop_core.registry import Registry


def test_signed_angle_follows_atan2_convention():
    x = np.array([[1.0, 0.0]])
    assert signed_angle(x, np.array([[0.0, 1.0]]))[0] == pytest.approx(np.pi / 2)  # y down
    assert signed_angle(x, np.array([[0.0, -1.0]]))[0] == pytest.approx(3 * np.pi / 2)
    assert signed_angle(x, np.array([[-1.0, 0.0]]))[0] == pytest.approx(np.pi)


def test_pair_angles_of_a_hand_made_pair():
    # s0 along +x at the origin, s1 along +y with its midpoint at (10, 0)
    direction = np.array([[1.0, 0.0], [0.0, 1.0]])
    mid = np.array([[0.0, 0.0], [10.0, 0.0]])
    alpha, beta, valid = pair_angles(direction, mid, np.array([0]), np.array([[1]]))
    assert valid.all()
    assert alpha[0, 0] == pytest.approx(0.0)          # t = +x, along s0
    assert beta[0, 0] == pytest.approx(np.pi / 2)     # from +y to -t = -x: +90 degrees
    _, _, valid = pair_angles(direction, mid, np.array([0]), np.array([[2]]))
    assert not valid.any()                            # index N: no neighbour


def test_angle_histogram_soft_voting_and_norm():
    h = angle_histogram(np.array([[np.pi / 12]]), np.array([[np.pi / 12]]),
                        np.array([[True]]), 12)
    assert h.shape == (1, 144)
    assert np.count_nonzero(h) == 1 and h[0, 0] == pytest.approx(1.0)  # a bin centre: one cell
    h = angle_histogram(np.array([[0.0]]), np.array([[np.pi / 12]]), np.array([[True]]), 12)
    # on a boundary: split between bins 11 and 0 of alpha (circular)
    assert np.count_nonzero(h) == 2 and h[0, 0] == pytest.approx(h[0, 11 * 12])
    assert np.linalg.norm(h) == pytest.approx(1.0)


def test_bold_descriptors_are_similarity_invariant():
    rng = np.random.default_rng(0)
    seg = rng.uniform(0, 200, (40, 2, 2))
    phi, s, t = 2.1, 1.7, np.array([30.0, -12.0])
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    moved = (s * seg.reshape(-1, 2) @ rot.T + t).reshape(-1, 2, 2)
    a = bold_descriptors(seg, (5, 10), 12)
    b = bold_descriptors(moved, (5, 10), 12)
    assert a.shape == (40, 2 * 144)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    # a different arrangement gives different descriptors
    other = bold_descriptors(rng.uniform(0, 200, (40, 2, 2)), (5, 10), 12)
    assert np.linalg.norm(a - other, axis=1).mean() > 0.3
    assert bold_descriptors(np.zeros((0, 2, 2)), (5,), 12).shape == (0, 144)


def test_orient_segments_uses_the_gradient_not_the_endpoint_order():
    img = np.zeros((100, 100), np.uint8)
    img[:, 50:] = 200  # bright right half: gradient along +x
    seg = np.array([[[50.0, 20.0], [50.0, 80.0]]])
    a = orient_segments(seg, img)
    b = orient_segments(seg[:, ::-1], img)
    np.testing.assert_allclose(a, b)
    d = a[0, 1] - a[0, 0]
    # gradient g = +x on the left of start -> end in the y-down frame: cross(d, g) < 0, so the
    # segment runs down the image (+y)
    assert d[0] * 0.0 - d[1] * 1.0 < 0 and d[1] > 0


def untextured_part():
    """A flat orange polygon, 200 x 120 px, with two notches, a round and a square hole."""
    w, h = 200, 120
    mask = np.zeros((h, w), np.uint8)
    poly = np.array([[0, 0], [120, 0], [120, 25], [150, 25], [150, 0], [199, 0], [199, 119],
                     [60, 119], [60, 90], [30, 90], [30, 119], [0, 119]], np.int32)
    cv2.fillPoly(mask, [poly], 255)
    cv2.circle(mask, (90, 60), 18, 0, -1)
    cv2.rectangle(mask, (150, 60), (175, 85), 0, -1)
    colour = np.zeros((h, w, 3), np.uint8)
    colour[:] = (60, 140, 200)
    return colour, mask


def table(seed: int, colour=(200, 200, 195), grain: float = 6.0, h=480, w=640):
    """A plain, lightly grained table top."""
    rng = np.random.default_rng(seed)
    im = np.full((h, w, 3), colour, np.float32) + rng.normal(0, grain, (h, w, 1))
    return cv2.GaussianBlur(im, (0, 0), 1.0).clip(0, 255).astype(np.uint8)


def paste(canvas, patch, mask, cx, cy, phi, scale=1.0):
    ph, pw = patch.shape[:2]
    half = np.array([(pw - 1) / 2, (ph - 1) / 2])
    rot = scale * np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    m = np.hstack([rot, (np.array([cx, cy]) - rot @ half)[:, None]])
    h, w = canvas.shape[:2]
    warped = cv2.warpAffine(patch, m, (w, h))
    alpha = cv2.warpAffine(mask, m, (w, h))[..., None] / 255.0
    out = canvas * (1 - alpha) + warped * alpha
    return out.round().astype(np.uint8), np.array([cx, cy, pw * scale, ph * scale,
                                                   phi % (2 * np.pi)])


@pytest.fixture(scope="module")
def fitted():
    part, mask = untextured_part()
    img, box = paste(table(1), part, mask, 300, 220, 0.0)
    return build_bold(1, None).fit_images([img], [box[None]], [np.array([0])])


@pytest.mark.parametrize("cx, cy, deg, scale, seed, colour", [
    (330.4, 250.2, -71.0, 1.0, 2, (180, 185, 190)),
    (250.0, 300.5, 163.0, 1.0, 3, (120, 120, 125)),   # darker table: contrast reversed
    (420.7, 200.3, 12.5, 1.0, 4, (215, 205, 190)),
    (310.2, 230.9, 228.0, 1.15, 5, (200, 200, 195)),  # the camera lifted: larger in the image
])
def test_bold_recovers_pasted_pose_of_an_untextured_part(fitted, cx, cy, deg, scale, seed,
                                                         colour):
    part, mask = untextured_part()
    img, truth = paste(table(seed, colour), part, mask, cx, cy, np.deg2rad(deg), scale)
    pred = fitted.predict([img])[0]
    assert len(pred["obb"]) == 1, pred
    obb = pred["obb"][0]
    assert np.hypot(*(obb[:2] - truth[:2])) < 2.0
    assert np.rad2deg(angle_difference(obb[4], truth[4])) < 2.0
    np.testing.assert_allclose(obb[2:4], truth[2:4], rtol=0.02)
    assert obb[2] / obb[3] == pytest.approx(truth[2] / truth[3])  # the box is never distorted
    assert 0 < pred["score"][0] <= 1


def test_contrast_reversal_needs_the_reversed_twin():
    part, mask = untextured_part()
    img, box = paste(table(1), part, mask, 300, 220, 0.0)
    dark, _ = paste(table(3, (120, 120, 125)), part, mask, 250, 300.5, np.deg2rad(163))
    one = build_bold(1, {"bold_both_polarities": False})
    one.fit_images([img], [box[None]], [np.array([0])])
    assert one.templates.num_templates == 1
    assert len(one.predict([dark])[0]["obb"]) == 0  # BOLD's orientation follows the gradient
    two = build_bold(1, None).fit_images([img], [box[None]], [np.array([0])])
    assert two.templates.num_templates == 2 and len(two.predict([dark])[0]["obb"]) == 1


def test_bold_finds_nothing_on_an_empty_table(fitted):
    assert len(fitted.predict([table(7)])[0]["obb"]) == 0


def test_bold_extractor_features_are_segments():
    part, mask = untextured_part()
    img, _ = paste(table(1), part, mask, 300, 220, 0.4)
    f = BoldExtractor()(img)
    assert len(f) >= 10 and f.segments.shape == (len(f), 2, 2)
    np.testing.assert_allclose(f.points, f.segments.mean(1))
    d = f.segments[:, 1] - f.segments[:, 0]
    np.testing.assert_allclose(f.angles, np.arctan2(d[:, 1], d[:, 0]))
    assert f.descriptors.shape == (len(f), 3 * 144)
    with pytest.raises(ValueError, match="k_values"):
        BoldExtractor(k_values=())


def test_bold_registers_as_a_baseline():
    reg = Registry(store_configs=False)
    plugin.loop_register_plugins(reg)
    entry = reg.get("bold")
    assert entry.kind == "baseline" and entry.factory is build_bold
    assert entry.config["bold_k"] == CONFIG["bold_k"] and entry.config["name"] == "bold"
    det = entry.factory(2, entry.config)
    assert det.extractor.descriptor_size == len(CONFIG["bold_k"]) * CONFIG["bold_bins"] ** 2
