"""Angle codec: bins that wrap, per-class symmetry, offsets, o2u / u2o (both methods)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loop_core.codec import AngleCodec, o2u, u2o
from loop_core.geometry import angle_difference, iou_pairs, obb_to_aabb

SETTINGS = settings(max_examples=80, deadline=None)
STEPS = [1.0, 5.0, 7.0, 10.0, 15.0, 20.0, 25.0, 30.0, 45.0, 50.0, 90.0, 360.0]


# ---------------------------------------------------------------- construction
def test_bins_offsets_and_sizes_per_symmetry():
    codec = AngleCodec(4, step_deg=10, symmetry=[1, 2, 4, 0])
    assert codec.bins_per_class.tolist() == [36, 18, 9, 1]
    assert codec.offsets.tolist() == [0, 36, 54, 63]
    assert codec.num_expanded == 64
    np.testing.assert_allclose(codec.period([0, 1, 2, 3]), [2 * np.pi, np.pi, np.pi / 2, 0.0])
    assert codec.step == pytest.approx(np.deg2rad(10))
    assert codec.expanded_of(1).tolist() == list(range(36, 54))
    assert codec.expanded_of(3).tolist() == [63]


@pytest.mark.parametrize("step", STEPS)
def test_bin_count_is_ceil_of_period_over_step(step):
    codec = AngleCodec(3, step_deg=step, symmetry=[1, 2, 4])
    expected = [int(np.ceil(round(p / step, 9))) for p in (360.0, 180.0, 90.0)]
    assert codec.bins_per_class.tolist() == expected


def test_default_symmetry_is_full_turn_and_matches_paper_formula():
    codec = AngleCodec(5, step_deg=10)
    k = 36
    assert codec.bins_per_class.tolist() == [k] * 5
    rng = np.random.default_rng(0)
    c = rng.integers(0, 5, 500)
    t = rng.uniform(0, 2 * np.pi, 500)
    bins = np.mod(np.floor(t / codec.step + 0.5).astype(int), k)
    np.testing.assert_array_equal(codec.encode(c, t), c * k + bins)


@pytest.mark.parametrize("sym", [[2, 2, 2], [4, 4, 4]])
def test_offsets_equal_c_times_k_when_classes_share_k(sym):
    codec = AngleCodec(3, step_deg=15, symmetry=sym)
    k = codec.bins_per_class[0]
    c = np.repeat(np.arange(3), 7)
    t = np.tile(np.linspace(0, 6, 7), 3)
    _, bins = codec.split(codec.encode(c, t))
    np.testing.assert_array_equal(codec.encode(c, t), c * k + bins)


def test_wrap_359_degrees_is_bin_zero():
    codec = AngleCodec(1, step_deg=10)
    deg = np.array([359.0, 355.0, 354.9, 360.0, -1.0, 0.0, 4.9, 5.0])
    assert codec.encode(np.zeros(8, int), np.deg2rad(deg)).tolist() == [0, 0, 35, 0, 0, 0, 0, 1]
    half = AngleCodec(1, step_deg=10, symmetry=[2])
    assert half.encode([0, 0], np.deg2rad([179.0, 359.0])).tolist() == [0, 0]


def test_round_class_has_one_bin_and_angle_zero():
    codec = AngleCodec(2, step_deg=10, symmetry=[1, 0])
    e = codec.encode([1, 1, 1], [0.0, 1.0, 4.0])
    assert e.tolist() == [36, 36, 36]
    cls, theta = codec.decode(e)
    assert cls.tolist() == [1, 1, 1] and theta.tolist() == [0.0, 0.0, 0.0]


@given(st.sampled_from(STEPS), st.sampled_from([0, 1, 2, 4]),
       st.lists(st.floats(-20.0, 20.0, allow_nan=False), min_size=1, max_size=30))
@SETTINGS
def test_decode_encode_within_half_step(step, sym, thetas):
    codec = AngleCodec(3, step_deg=step, symmetry=[1, sym, 4])
    t = np.array(thetas)
    c = np.full(len(t), 1)
    cls, dec = codec.decode(codec.encode(c, t))
    assert (cls == 1).all()
    period = codec.period(c)
    assert (angle_difference(dec, t, period) <= codec.step / 2 + 1e-9).all()
    assert ((dec >= 0) & ((dec < period) | (period == 0))).all()


def test_split_and_decode_agree_with_tables():
    codec = AngleCodec(3, step_deg=30, symmetry=[1, 2, 0])
    e = np.arange(codec.num_expanded)
    cls, bins = codec.split(e)
    np.testing.assert_array_equal(codec.offsets[cls] + bins, e)
    np.testing.assert_array_equal(codec.base_class, cls)
    np.testing.assert_allclose(codec.decode(e)[1], bins * codec.step)


def test_shapes_are_kept():
    codec = AngleCodec(2, step_deg=10)
    e = codec.encode(np.zeros((2, 3), int), np.zeros((2, 3)))
    assert e.shape == (2, 3)
    cls, theta = codec.decode(e)
    assert cls.shape == theta.shape == (2, 3)


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="not one of"):
        AngleCodec(2, symmetry=[1, 3])
    with pytest.raises(ValueError, match="one order per class"):
        AngleCodec(2, symmetry=[1])
    with pytest.raises(ValueError, match="step_deg"):
        AngleCodec(2, step_deg=0)
    with pytest.raises(ValueError, match=">= 1"):
        AngleCodec(0)
    with pytest.raises(TypeError):
        AngleCodec(2.5)
    codec = AngleCodec(2, step_deg=10)
    with pytest.raises(ValueError, match="out of range"):
        codec.encode([2], [0.0])
    with pytest.raises(ValueError, match="out of range"):
        codec.encode([-1], [0.0])
    with pytest.raises(ValueError, match="out of range"):
        codec.decode([72])
    with pytest.raises(ValueError, match="same shape"):
        codec.encode([0, 1], [0.0])
    with pytest.raises(ValueError, match="finite"):
        codec.encode([0], [np.nan])
    with pytest.raises(ValueError, match="whole numbers"):
        codec.decode([1.5])


# ---------------------------------------------------------------- o2u / u2o
def _bin_centre_boxes(codec: AngleCodec, ratio: float, cls: int, rng) -> np.ndarray:
    """One OBB per bin centre of ``cls`` (plus the wrap just below 2*pi), with ``w/h = ratio``."""
    angles = codec.bin_angles[codec.expanded_of(cls)]
    angles = np.concatenate([angles, [2 * np.pi - 1e-12]])
    n = len(angles)
    h = rng.uniform(8, 60, n)
    return np.column_stack([rng.uniform(100, 900, (n, 2)), ratio * h, h, angles])


def test_o2u_gives_hull_and_expanded_class():
    codec = AngleCodec(2, step_deg=10, symmetry=[1, 2])
    obbs = np.array([[50, 60, 30, 10, np.deg2rad(200)], [10, 10, 5, 5, np.deg2rad(200)]])
    aabbs, e = o2u(obbs, [0, 1], codec)
    np.testing.assert_allclose(aabbs, obb_to_aabb(obbs))
    assert e.tolist() == [20, 36 + 2]


@pytest.mark.parametrize("method", ["lsq", "paper"])
@pytest.mark.parametrize("step", [5.0, 9.0, 10.0, 15.0, 45.0])
@pytest.mark.parametrize("ratio", [1.0, 1.5, 2.0, 3.0, 4.0, 5.0])
def test_u2o_inverts_o2u_on_bin_centres(method, step, ratio):
    # Both methods are exact on a noiseless AABB at a bin centre (45 degrees is one for steps
    # 5, 9, 15 and 45; the wrap just below 360 is included): the paper's leftmost-vertex scaling
    # needs only W, and the lsq fit is consistent there.
    if step != 10.0:
        assert np.isclose(np.pi / 4 / np.deg2rad(step) % 1, 0)  # 45 degrees is a bin centre
    rng = np.random.default_rng(int(step * 10 + ratio * 100))
    codec = AngleCodec(2, step_deg=step, symmetry=[1, 2])
    ratios = np.array([ratio, ratio])
    for cls in (0, 1):
        obbs = _bin_centre_boxes(codec, ratio, cls, rng)
        aabbs, e = o2u(obbs, np.full(len(obbs), cls), codec)
        back, classes = u2o(aabbs, e, codec, ratios, method=method)
        assert (classes == cls).all()
        np.testing.assert_allclose(back[:, :2], 0.5 * (aabbs[:, :2] + aabbs[:, 2:]))
        assert iou_pairs(back, obbs).min() >= 0.99
        dtheta = angle_difference(back[:, 4], obbs[:, 4], codec.period(classes))
        assert dtheta.max() < 1e-9


def test_u2o_round_class_returns_axis_aligned_box():
    codec = AngleCodec(2, step_deg=10, symmetry=[1, 0])
    obbs, cls = u2o([[0, 0, 20, 10]], codec.encode([1], [0.0]), codec, [1.0, 2.0])
    np.testing.assert_allclose(obbs[0], [10, 5, 20, 10, 0])
    assert cls.tolist() == [1]


def test_lsq_exact_solve_recovers_a_wrong_ratio_away_from_45_degrees():
    # With the prior switched off the 2x2 solve reproduces any box whose angle is known.
    codec = AngleCodec(1, step_deg=10)
    angles = np.deg2rad([0, 10, 20, 30, 60, 70, 80, 90, 110, 200, 330])
    obbs = np.column_stack([np.full((11, 2), 200.0), np.full(11, 60.0), np.full(11, 15.0), angles])
    aabbs, e = o2u(obbs, np.zeros(11, int), codec)
    back, _ = u2o(aabbs, e, codec, [1.0], method="lsq", ratio_weight=0.0)  # true ratio is 4
    np.testing.assert_allclose(back[:, 2:4], obbs[:, 2:4], rtol=1e-9)
    paper, _ = u2o(aabbs, e, codec, [1.0], method="paper")
    assert iou_pairs(paper, obbs).max() < 0.6  # the paper method trusts the wrong ratio


def test_lsq_at_45_degrees_falls_back_on_the_ratio():
    codec = AngleCodec(1, step_deg=45)
    obbs = np.array([[0, 0, 40, 10, np.pi / 4]])
    aabbs, e = o2u(obbs, [0], codec)
    for weight in (1e-6, 1.0, np.inf):
        back, _ = u2o(aabbs, e, codec, [4.0], ratio_weight=weight)
        np.testing.assert_allclose(back[0, 2:4], [40, 10], rtol=1e-6)


def test_lsq_uses_both_extents_under_noise():
    # On jittered AABBs the fit of both extents beats the paper's single-extent scaling on
    # average (the u2o_methods benchmark measures it over many conditions).
    rng = np.random.default_rng(7)
    codec = AngleCodec(1, step_deg=10)
    n = 4000
    h = rng.uniform(20, 80, n)
    ratio = 2.5
    obbs = np.column_stack([rng.uniform(200, 800, (n, 2)), ratio * h, h,
                            rng.uniform(0, 2 * np.pi, n)])
    aabbs, e = o2u(obbs, np.zeros(n, int), codec)
    noisy = aabbs + rng.normal(0, 2.0, aabbs.shape)
    iou = {m: iou_pairs(u2o(noisy, e, codec, [ratio], method=m)[0], obbs).mean()
           for m in ("lsq", "paper")}
    assert iou["lsq"] > iou["paper"] + 0.01


def test_u2o_bad_inputs_raise_clear_errors():
    codec = AngleCodec(2, step_deg=10)
    box = np.array([[0, 0, 10, 5]])
    with pytest.raises(ValueError, match="unknown method"):
        u2o(box, [0], codec, [1, 1], method="magic")
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        u2o(box, [0], codec, [1, 1, 1])
    with pytest.raises(ValueError, match="positive"):
        u2o(box, [0], codec, [1, 0])
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        u2o(np.zeros((1, 3)), [0], codec, [1, 1])
    with pytest.raises(ValueError, match="x2 < x1"):
        u2o([[10, 0, 0, 5]], [0], codec, [1, 1])
    with pytest.raises(ValueError, match="one per AABB row"):
        u2o(box, [0, 1], codec, [1, 1])
    with pytest.raises(ValueError, match="out of range"):
        u2o(box, [99], codec, [1, 1])
    with pytest.raises(ValueError, match="one per OBB row"):
        o2u(np.zeros((2, 5)), [0], codec)
    with pytest.raises(ValueError, match="out of range"):
        o2u(np.zeros((1, 5)), [5], codec)


def test_empty_inputs():
    codec = AngleCodec(2, step_deg=10)
    aabbs, e = o2u(np.zeros((0, 5)), np.zeros(0, int), codec)
    assert aabbs.shape == (0, 4) and e.shape == (0,)
    obbs, cls = u2o(np.zeros((0, 4)), np.zeros(0, int), codec, [1, 1])
    assert obbs.shape == (0, 5) and cls.shape == (0,)


@pytest.mark.parametrize("method", ["lsq", "paper"])
def test_fit_obbs_is_exact_for_any_known_angle(method):
    # The wrapper feeds refined (off-centre) angles and per-box ratios.
    from loop_core.codec import fit_obbs

    rng = np.random.default_rng(11)
    n = 500
    h = rng.uniform(5, 90, n)
    ratio = rng.uniform(0.2, 6.0, n)
    obbs = np.column_stack([rng.uniform(0, 640, (n, 2)), ratio * h, h,
                            rng.uniform(0, 2 * np.pi, n)])
    got = fit_obbs(obb_to_aabb(obbs), obbs[:, 4], ratio, method=method)
    np.testing.assert_allclose(got, obbs, rtol=1e-7, atol=1e-7)
    assert iou_pairs(got, obbs).min() > 0.999999
    with pytest.raises(ValueError, match="one per AABB row"):
        fit_obbs(obb_to_aabb(obbs), obbs[:5, 4], ratio, method=method)


def test_angle_codec_refuses_a_step_that_makes_too_many_bins():
    with pytest.raises(ValueError, match="step_deg"):
        AngleCodec(3, step_deg=1e-3)
    assert AngleCodec(1, step_deg=0.5).num_expanded == 720


def _thin_parts(n: int, ratio: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    length = rng.uniform(200.0, 370.0, n)
    return np.column_stack([rng.uniform(200, 440, n), rng.uniform(150, 330, n), length,
                            length / ratio, rng.uniform(0.0, 2 * np.pi, n)])


def _heading_gap(a: np.ndarray, b: np.ndarray, period: float = 2 * np.pi) -> np.ndarray:
    return np.abs((a - b + period / 2) % period - period / 2)


def test_the_box_angle_fit_recovers_an_elongated_parts_heading_from_its_aabb():
    """:func:`fit_obbs_angles` on exact AABBs of 8:1 parts decoded up to 4.9 degrees off: with
    little box noise assumed the heading comes back to 0.5 degree (median 0.05), or, within 4.9
    degrees of 0 or 90 degrees, to its mirror image (the same AABB);
    with the default noise the prior still weighs, and 95% of the headings come closer than
    decoded, the mean IoU from 0.85 to over 0.95."""
    from loop_core.codec import fit_obbs_angles, fit_obbs_modes
    from loop_core.geometry import iou_matrix, obb_to_aabb

    true = _thin_parts(200, 8.0)
    rng = np.random.default_rng(1)
    decoded = true[:, 4] + rng.uniform(-np.radians(4.9), np.radians(4.9), len(true))
    ratios, shares = np.full((len(true), 1), 8.0), np.ones((len(true), 1))
    aabbs = obb_to_aabb(true)
    exact = fit_obbs_angles(aabbs, decoded, ratios, shares, np.radians(10), np.radians(5),
                            box_noise=0.01)
    images = np.stack([true[:, 4], -true[:, 4], np.pi - true[:, 4], np.pi + true[:, 4]], axis=1)
    gaps = _heading_gap(exact[:, 4, None], images)
    which = gaps.argmin(axis=1)
    assert np.degrees(gaps.min(axis=1)).max() < 0.5
    assert np.degrees(np.median(gaps.min(axis=1))) < 0.05
    mirrored = which != 0  # only where the mirror image is within the decoding's error
    assert (_heading_gap(true[mirrored, 4], 0.0, np.pi / 2) < np.radians(4.9)).all()
    np.testing.assert_allclose(exact[~mirrored, 2:4], true[~mirrored, 2:4], rtol=0.02)

    fitted = fit_obbs_angles(aabbs, decoded, ratios, shares, np.radians(10), np.radians(5))
    kept = fit_obbs_modes(aabbs, decoded, ratios, shares)
    closer = _heading_gap(fitted[:, 4], true[:, 4]) < _heading_gap(kept[:, 4], true[:, 4])
    assert closer.mean() >= 0.95
    iou = [iou_matrix(fitted[i:i + 1], true[i:i + 1])[0, 0] for i in range(len(true))]
    before = [iou_matrix(kept[i:i + 1], true[i:i + 1])[0, 0] for i in range(len(true))]
    assert np.mean(iou) > 0.95 and np.mean(before) < 0.86


def test_the_box_angle_fit_keeps_the_decoded_heading_where_the_aabb_cannot_tell():
    """A square part (every heading has the same extents), a round part (span 0) and a part
    decoded exactly keep their heading; the fit never leaves ``span``; between two mirror
    images that fit equally (a part near 0 degrees) it takes the one nearest the decoded
    heading."""
    from loop_core.codec import fit_obbs_angles
    from loop_core.geometry import obb_to_aabb

    square = np.array([[100.0, 100.0, 60.0, 60.0, np.radians(30.0)]])
    decoded = np.array([np.radians(33.0)])
    out = fit_obbs_angles(obb_to_aabb(square), decoded, [[1.0]], [[1.0]], np.radians(10),
                          np.radians(5))
    assert np.degrees(_heading_gap(out[0, 4], decoded[0])) < 0.3
    bar = np.array([[100.0, 100.0, 300.0, 30.0, np.radians(40.0)]])
    out = fit_obbs_angles(obb_to_aabb(bar), np.radians([45.0]), [[10.0]], [[1.0]], 0.0, 0.1)
    assert out[0, 4] == pytest.approx(np.radians(45.0))
    out = fit_obbs_angles(obb_to_aabb(bar), np.radians([55.0]), [[10.0]], [[1.0]],
                          np.radians(5), np.radians(5))
    assert np.degrees(out[0, 4]) >= 50.0 - 1e-9  # 40 degrees is out of reach
    near_zero = np.array([[100.0, 100.0, 300.0, 30.0, np.radians(2.0)]])
    out = fit_obbs_angles(obb_to_aabb(near_zero), np.radians([-1.0]), [[10.0]], [[1.0]],
                          np.radians(10), np.radians(5))
    assert np.degrees(_heading_gap(out[0, 4], np.radians(-2.0))) < 0.2  # the mirror of 2 deg
    with pytest.raises(ValueError, match="span"):
        fit_obbs_angles(obb_to_aabb(bar), [0.0], [[10.0]], [[1.0]], -1.0, 0.1)
    assert fit_obbs_angles(np.zeros((0, 4)), [], np.zeros((0, 1)), np.zeros((0, 1)), 0.1,
                           0.1).shape == (0, 5)


def test_the_box_angle_fit_picks_the_shape_and_heading_together():
    """With two shapes of a class (ratios 3 and 8, the 3:1 the commoner), exact AABBs of 8:1
    parts away from 45 degrees: decoded at the true heading, every one is fitted as 8:1 there;
    decoded 2 degrees off, at least 90% (a 3:1 box at another heading can have the same
    extents: the priors decide)."""
    from loop_core.codec import fit_obbs_angles
    from loop_core.geometry import obb_to_aabb

    true = _thin_parts(200, 8.0, seed=3)
    true = true[np.abs(np.cos(2 * true[:, 4])) > 0.5]
    n = len(true)
    for off, share in ((0.0, 1.0), (2.0, 0.9)):
        fitted = fit_obbs_angles(obb_to_aabb(true), true[:, 4] + np.radians(off),
                                 np.tile([3.0, 8.0], (n, 1)), np.tile([0.6, 0.4], (n, 1)),
                                 np.radians(10), np.radians(5))
        right = ((np.abs(fitted[:, 2] / fitted[:, 3] / 8.0 - 1.0) < 0.03)
                 & (np.degrees(_heading_gap(fitted[:, 4], true[:, 4])) < 0.5))
        assert right.mean() >= share, (off, right.mean())
