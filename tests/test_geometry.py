"""Geometry: OBB conversions, exact polygon IoU against shapely, OIoU, degenerate inputs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loop_core import geometry
from loop_core.geometry import (
    corners_to_obb,
    iou_matrix,
    iou_pairs,
    normalize_angle,
    obb_to_aabb,
    obb_to_corners,
    oiou_matrix,
    oiou_pairs,
    overlap_matrix,
    transform_obbs,
)

TOL = 1e-7
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

coord = st.floats(-500.0, 1500.0, allow_nan=False)
size = st.floats(0.5, 300.0, allow_nan=False)
angle = st.floats(0.0, 2 * np.pi, allow_nan=False, exclude_max=True)


@st.composite
def obb(draw):
    return np.array([draw(coord), draw(coord), draw(size), draw(size), draw(angle)])


@st.composite
def obb_sets(draw, max_n=6):
    n = draw(st.integers(1, max_n))
    # Centres in a small window so that many pairs overlap.
    cx = draw(st.lists(st.floats(0, 120), min_size=n, max_size=n))
    cy = draw(st.lists(st.floats(0, 120), min_size=n, max_size=n))
    w = draw(st.lists(size, min_size=n, max_size=n))
    h = draw(st.lists(size, min_size=n, max_size=n))
    t = draw(st.lists(angle, min_size=n, max_size=n))
    return np.column_stack([cx, cy, w, h, t])


# shapely's default floating-point overlay is not robust for nearly coincident polygons: a fuzz
# of 200k boxes sharing an edge (GEOS 3.14) returned a MultiPoint or an empty geometry for ~0.4 %
# of the pairs (IoU 0 instead of ~0.5..1), and ~0.005 % for nearly identical or quarter-turned
# squares-like boxes. With a fixed precision grid GEOS uses snap-rounding (OverlayNG), which is
# robust; 1e-10 px moves the area by far less than the 1e-7 tolerance.
GRID = 1e-10


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference IoU matrix from shapely (snap-rounded overlay) over the same corners."""
    pa = shapely.polygons(obb_to_corners(a))
    pb = shapely.polygons(obb_to_corners(b))
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :], grid_size=GRID))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def _strict():
    """Turn every numpy floating-point warning into an error for the block."""
    return np.errstate(all="raise")


# ---------------------------------------------------------------- conversions
@given(obb())
@SETTINGS
def test_corners_obb_round_trip(box):
    back = corners_to_obb(obb_to_corners(box))[0]
    np.testing.assert_allclose(back[:4], box[:4], rtol=1e-9, atol=1e-9)
    assert geometry.angle_difference(back[4], box[4]) < 1e-9


def test_corner_convention_at_zero_and_quarter_turn():
    c = obb_to_corners([10, 20, 4, 2, 0.0])[0]
    np.testing.assert_allclose(c, [[8, 19], [12, 19], [12, 21], [8, 21]])  # p0 top-left
    c = obb_to_corners([0, 0, 4, 2, np.pi / 2])[0]
    # Positive theta turns clockwise on a y-down screen: the heading points down.
    np.testing.assert_allclose(c[1] - c[0], [0, 4], atol=1e-12)


@given(obb())
@SETTINGS
def test_aabb_is_hull_of_corners(box):
    c = obb_to_corners(box)[0]
    np.testing.assert_allclose(obb_to_aabb(box)[0], [*c.min(0), *c.max(0)], atol=1e-9)


# ---------------------------------------------------------------- IoU vs shapely
@given(obb_sets(), obb_sets())
@SETTINGS
def test_iou_matches_shapely_random(a, b):
    np.testing.assert_allclose(iou_matrix(a, b), shapely_iou(a, b), atol=TOL, rtol=0)


@given(obb(), st.floats(1e-12, 1e-5), st.integers(0, 2**31 - 1))
@SETTINGS
def test_iou_matches_shapely_nearly_identical(a, eps, seed):
    rng = np.random.default_rng(seed)
    b = a + rng.normal(0, eps, 5) * np.array([1, 1, 1, 1, 1e-3])
    b[2:4] = np.abs(b[2:4])
    got = iou_matrix(a, b[None])
    np.testing.assert_allclose(got, shapely_iou(a[None], b[None]), atol=TOL, rtol=0)
    assert got[0, 0] > 0.99


@given(obb())
@SETTINGS
def test_iou_identical_is_one(a):
    assert iou_matrix(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)


@given(obb(), st.floats(0.05, 0.95), st.floats(0.05, 0.95), st.floats(-1, 1), st.floats(-1, 1),
       angle)
@SETTINGS
def test_iou_contained(a, fw, fh, ox, oy, turn):
    # b is a smaller box, turned by any angle, strictly inside a.
    w, h = a[2] * fw, a[3] * fh
    half_diag = 0.5 * np.hypot(w, h)
    room = 0.5 * min(a[2], a[3]) - half_diag
    if room <= 0:  # a turned b would stick out: keep it axis-aligned with a instead
        turn, room = 0.0, 0.5 * min(a[2] - w, a[3] - h)
    local = np.array([ox, oy]) * room * 0.9
    c, s = np.cos(a[4]), np.sin(a[4])
    centre = a[:2] + [c * local[0] - s * local[1], s * local[0] + c * local[1]]
    b = np.array([*centre, w, h, (a[4] + turn) % (2 * np.pi)])
    got = iou_matrix(a, b)[0, 0]
    assert got == pytest.approx(w * h / (a[2] * a[3]), abs=TOL)
    np.testing.assert_allclose(got, shapely_iou(a[None], b[None])[0, 0], atol=TOL)


@given(obb(), st.floats(0.05, 1.0), st.booleans())
@SETTINGS
def test_iou_strip_sharing_three_edges(a, frac, along_width):
    # b is a strip of a that shares three of its edges (collinear edges, coincident corners).
    b = a.copy()
    c, s = np.cos(a[4]), np.sin(a[4])
    if along_width:
        b[3] = a[3] * frac
        off = (a[3] - b[3]) / 2
        b[0:2] += [-s * off, c * off]
    else:
        b[2] = a[2] * frac
        off = (a[2] - b[2]) / 2
        b[0:2] += [c * off, s * off]
    expected = b[2] * b[3] / (a[2] * a[3])
    assert iou_matrix(a, b)[0, 0] == pytest.approx(expected, abs=TOL)
    np.testing.assert_allclose(iou_matrix(a, b), shapely_iou(a[None], b[None]), atol=TOL)


@given(obb_sets(), obb_sets())
@SETTINGS
def test_overlap_matrix_is_iou_above_zero(a, b):
    got, iou = overlap_matrix(a, b), iou_matrix(a, b)
    assert got.shape == iou.shape and got.dtype == bool
    clear = (iou > 1e-9) | (iou == 0)  # away from a grazing contact, where rounding decides
    assert np.array_equal(got[clear], iou[clear] > 0)
    assert np.array_equal(overlap_matrix(b, a), got.T)


@given(obb(), st.sampled_from([0, 1, 2, 3]), st.floats(-0.5, 0.5), st.floats(1e-6, 0.5))
@SETTINGS
def test_overlap_matrix_touching_apart_and_inside(a, side, slide, gap):
    c, s = np.cos(a[4]), np.sin(a[4])
    along, across = np.array([c, s]), np.array([-s, c])
    step = (a[2] * along + slide * a[3] * across) if side < 2 else (a[3] * across + slide * a[2] * along)
    sign = 1 if side % 2 == 0 else -1
    touching = np.array([*(a[:2] + sign * step), *a[2:]])
    apart = np.array([*(a[:2] + sign * step * (1 + gap)), *a[2:]])
    inside = np.array([*a[:2], a[2] * 0.5, a[3] * 0.5, a[4] + 0.3])
    assert overlap_matrix(a, np.stack([touching, apart, inside, a])).tolist() == [
        [False, False, True, True]]
    flat = np.array([*a[:2], 0.0, a[3], a[4]])  # no area: overlaps nothing, as its IoU is 0
    assert not overlap_matrix(flat, a).any() and overlap_matrix(np.zeros((0, 5)), a).shape == (0, 1)


@given(obb(), st.sampled_from([0, 1, 2, 3]), st.floats(-0.5, 0.5))
@SETTINGS
def test_iou_touching_is_zero(a, side, slide):
    # b: a copy of a moved across one of its edges by exactly the box size (shares that edge).
    c, s = np.cos(a[4]), np.sin(a[4])
    along, across = np.array([c, s]), np.array([-s, c])
    if side in (0, 1):
        shift = (1 if side == 0 else -1) * a[2] * along + slide * a[3] * across
    else:
        shift = (1 if side == 2 else -1) * a[3] * across + slide * a[2] * along
    b = np.array([*(a[:2] + shift), a[2], a[3], a[4]])
    got = iou_matrix(a, b)
    assert got[0, 0] == pytest.approx(0.0, abs=TOL)
    np.testing.assert_allclose(got, shapely_iou(a[None], b[None]), atol=TOL)


@given(obb())
@SETTINGS
def test_iou_half_turned_is_one(a):
    b = a.copy()
    b[4] = (a[4] + np.pi) % (2 * np.pi)
    assert iou_matrix(a, b)[0, 0] == pytest.approx(1.0, abs=TOL)
    assert oiou_matrix(a, b, period=2 * np.pi)[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert oiou_matrix(a, b, period=np.pi)[0, 0] == pytest.approx(1.0, abs=TOL)


@given(obb_sets(), obb_sets())
@SETTINGS
def test_iou_symmetric(a, b):
    np.testing.assert_allclose(iou_matrix(a, b), iou_matrix(b, a).T, atol=1e-12, rtol=0)


@given(obb_sets(), obb_sets())
@SETTINGS
def test_iou_pairs_is_diagonal_of_matrix(a, b):
    n = min(len(a), len(b))
    np.testing.assert_allclose(iou_pairs(a[:n], b[:n]), np.diag(iou_matrix(a[:n], b[:n])),
                               atol=1e-12)


@pytest.mark.parametrize("a, frac", [
    ([8.34146516374199, 61.48651335556774, 37.22308586503997, 14.854890490218654,
      3.026915360670899], 0.76),
    ([27.404176196582096, 27.947241472730543, 84.53507292330224, 73.75822485099089,
      2.587444787381168], 0.91),
])
def test_iou_robust_where_floating_shapely_fails(a, frac):
    # Found by fuzzing: b is the strip of a along its first edge (they share three edges), and
    # shapely's floating overlay returns no area for it. The exact IoU is the strip's fraction.
    a = np.array(a)
    b = a.copy()
    b[3] = a[3] * frac
    off = (a[3] - b[3]) / 2
    b[0] -= np.sin(a[4]) * off
    b[1] += np.cos(a[4]) * off
    assert iou_matrix(a, b)[0, 0] == pytest.approx(frac, abs=1e-9)
    assert shapely_iou(a[None], b[None])[0, 0] == pytest.approx(frac, abs=1e-7)


def test_iou_matrix_chunking_matches_single_pass(monkeypatch):
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 200, (60, 2)), rng.uniform(5, 80, (60, 2)),
                         rng.uniform(0, 2 * np.pi, 60)])
    b = np.column_stack([rng.uniform(0, 200, (45, 2)), rng.uniform(5, 80, (45, 2)),
                         rng.uniform(0, 2 * np.pi, 45)])
    ref = iou_matrix(a, b)
    monkeypatch.setattr(geometry, "_PAIR_CHUNK", 7)
    monkeypatch.setattr(geometry, "_MASK_CELLS", 50)
    np.testing.assert_array_equal(iou_matrix(a, b), ref)
    np.testing.assert_allclose(ref, shapely_iou(a, b), atol=TOL)
    assert (ref > 0).sum() > 50  # the test really exercises clipping


# ---------------------------------------------------------------- degenerate and empty
def test_degenerate_boxes_give_zero_without_warnings():
    a = np.array([[10, 10, 0, 5, 0.3], [10, 10, 5, 0, 1.0], [10, 10, 0, 0, 0], [10, 10, 5, 5, 0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with _strict():
            m = iou_matrix(a, a)
            o = oiou_matrix(a, a, period=np.array([0.0, np.pi, 2 * np.pi, 0.0]))
            p = iou_pairs(a, a)
    expected = np.zeros((4, 4))
    expected[3, 3] = 1.0
    np.testing.assert_array_equal(m, expected)
    np.testing.assert_array_equal(o, expected)
    np.testing.assert_array_equal(p, np.diag(expected))


def test_empty_inputs_give_empty_matrices():
    a = np.array([[0, 0, 2, 2, 0.0]] * 3)
    empty = np.zeros((0, 5))
    assert iou_matrix(empty, a).shape == (0, 3)
    assert iou_matrix(a, empty).shape == (3, 0)
    assert iou_matrix([], []).shape == (0, 0)
    assert oiou_matrix(empty, a, period=np.zeros(0)).shape == (0, 3)
    assert oiou_matrix(a, empty, period=np.full(3, np.pi)).shape == (3, 0)
    assert iou_pairs(empty, empty).shape == (0,)


def test_disjoint_boxes_give_zero():
    a = np.array([[0, 0, 10, 10, 0.0]])
    b = np.array([[100, 0, 10, 10, 0.7]])
    assert iou_matrix(a, b)[0, 0] == 0.0


def test_known_value_quarter_overlap():
    a = np.array([[0, 0, 2, 2, 0.0]])
    b = np.array([[1, 1, 2, 2, np.pi / 2]])  # overlap 1x1, union 7
    assert iou_matrix(a, b)[0, 0] == pytest.approx(1 / 7, abs=1e-12)


def test_bad_inputs_raise_clear_errors():
    good = np.array([[0, 0, 2, 2, 0.0]])
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        iou_matrix(np.zeros((2, 4)), good)
    with pytest.raises(ValueError, match="not finite"):
        iou_matrix([[0, 0, np.nan, 2, 0]], good)
    with pytest.raises(ValueError, match="negative"):
        iou_matrix(good, [[0, 0, -1, 2, 0]])
    with pytest.raises(ValueError, match="same number of rows"):
        iou_pairs(good, np.vstack([good, good]))
    with pytest.raises(ValueError, match="one per row of a"):
        oiou_matrix(good, good, period=np.ones(2))
    with pytest.raises(ValueError, match=">= 0"):
        oiou_matrix(good, good, period=-1.0)


# ---------------------------------------------------------------- OIoU
def test_oiou_per_row_period():
    a = np.array([[0, 0, 10, 4, 0.2], [0, 0, 10, 4, 0.2], [0, 0, 10, 4, 0.2]])
    b = np.array([[0, 0, 10, 4, 0.2 + np.pi]])  # same box, half turned
    got = oiou_matrix(a, b, period=np.array([2 * np.pi, np.pi, 0.0]))[:, 0]
    np.testing.assert_allclose(got, [0.0, 1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(oiou_pairs(a, np.repeat(b, 3, 0), [2 * np.pi, np.pi, 0.0]), got)


@given(obb(), st.floats(0, np.pi))
@SETTINGS
def test_oiou_is_iou_times_cosine(a, turn):
    b = a.copy()
    b[4] = (a[4] + turn) % (2 * np.pi)
    iou = iou_matrix(a, b)[0, 0]
    got = oiou_matrix(a, b)[0, 0]
    assert got == pytest.approx(iou * max(np.cos(turn), 0.0), abs=1e-9)
    assert 0.0 <= got <= iou + 1e-12


def _reference_nms(iou, scores, groups, threshold):
    """The textbook loop over the full matrix: the reference greedy_nms must equal."""
    order = np.argsort(-scores, kind="stable")
    owner = np.full(len(scores), -1)
    keep = []
    for i in order:
        if owner[i] >= 0:
            continue
        owner[i] = i
        keep.append(i)
        owner[(owner < 0) & (groups == groups[i]) & (iou[i] > threshold)] = i
    return np.array(keep, np.int64), owner


def test_greedy_nms_is_the_textbook_loop_for_obbs_and_aabbs_with_groups():
    from loop_core.geometry import aabb_iou_matrix, greedy_nms, iou_matrix, obb_to_aabb

    rng = np.random.default_rng(3)
    for trial in range(20):
        n = int(rng.integers(1, 30))
        obb = np.column_stack([rng.uniform(0, 80, n), rng.uniform(0, 60, n),
                               rng.uniform(5, 40, n), rng.uniform(5, 20, n),
                               rng.uniform(0, 2 * np.pi, n)])
        scores = np.round(rng.uniform(0, 1, n), 1)  # ties: the input order decides
        groups = rng.integers(0, 3, n)
        for boxes, iou in ((obb, iou_matrix(obb, obb)),
                           (obb_to_aabb(obb), aabb_iou_matrix(obb_to_aabb(obb), obb_to_aabb(obb)))):
            keep, owner = greedy_nms(boxes, scores, 0.3, groups)
            ref_keep, ref_owner = _reference_nms(iou, scores, groups, 0.3)
            assert keep.tolist() == ref_keep.tolist() and owner.tolist() == ref_owner.tolist()
            assert (groups[owner] == groups).all() and (owner[keep] == keep).all()
    one, _ = greedy_nms(obb, scores, 0.3)  # no groups: one group
    assert one.tolist() == _reference_nms(iou_matrix(obb, obb), scores, np.zeros(n), 0.3)[0].tolist()
    assert greedy_nms(np.zeros((0, 4)), np.zeros(0), 0.5)[0].shape == (0,)
    with pytest.raises(ValueError, match=r"\(N, 5\) OBBs or \(N, 4\) AABBs"):
        greedy_nms(np.zeros((3, 3)), np.zeros(3), 0.5)


def test_greedy_nms_of_obbs_clips_only_what_the_hulls_allow_and_keeps_the_textbook_result():
    """The OBB path skips the pairs whose axis-aligned hulls bound the IoU at the threshold or
    less; at every threshold it keeps what the loop over the full :func:`iou_matrix` keeps,
    axis-aligned boxes on a grid (where the bound is the IoU itself, ties at the threshold)
    and boxes too thin to count (zero width) included."""
    from loop_core.geometry import greedy_nms, iou_matrix

    rng = np.random.default_rng(11)
    for trial in range(30):
        n = int(rng.integers(2, 40))
        turned = trial % 3 != 0
        obb = np.column_stack([rng.integers(0, 8, n) * 5.0, rng.integers(0, 6, n) * 5.0,
                               rng.integers(1, 5, n) * 10.0, rng.integers(1, 4, n) * 5.0,
                               rng.uniform(0, 2 * np.pi, n) if turned else np.zeros(n)])
        if trial % 5 == 0:
            obb[0, 3] = 0.0
        scores = np.round(rng.uniform(0, 1, n), 1)
        groups = rng.integers(0, 2, n)
        iou = iou_matrix(obb, obb)
        for threshold in (0.0, 0.1, 0.25, 0.3, 0.5, 0.8, 1.0):
            keep, owner = greedy_nms(obb, scores, threshold, groups)
            ref_keep, ref_owner = _reference_nms(iou, scores, groups, threshold)
            assert keep.tolist() == ref_keep.tolist(), (trial, threshold)
            assert owner.tolist() == ref_owner.tolist(), (trial, threshold)
    with pytest.raises(ValueError, match="not finite"):
        greedy_nms(np.array([[1.0, 1.0, 2.0, 1.0, 0.0], [np.nan, 1.0, 1.0, 1.0, 0.0]]),
                   np.array([0.9, 0.5]), 0.5)


# -- non-finite and huge boxes --------------------------------------------------------------------

def test_nan_is_refused_by_the_metrics_and_propagated_row_wise_by_the_primitives():
    """Documented in loop_core.geometry: the elementwise primitives keep IEEE semantics (a NaN
    row stays a NaN row, other rows are untouched); the metrics refuse non-finite boxes."""
    obb = np.array([[10.0, 10.0, 4.0, 2.0, 0.3], [np.nan, 1.0, 1.0, 1.0, 0.0]])
    for out in (obb_to_corners(obb), obb_to_aabb(obb), transform_obbs(obb, np.eye(2, 3)),
                corners_to_obb(obb_to_corners(obb))):
        out = out.reshape(2, -1)
        assert np.isfinite(out[0]).all() and np.isnan(out[1]).any()
    assert np.isnan(normalize_angle([0.5, np.nan])[1])
    for f in (iou_matrix, oiou_matrix):
        with pytest.raises(ValueError, match="not finite"):
            f(obb, obb[:1])


def test_huge_boxes_are_refused_by_the_metrics():
    huge = np.array([[1e155, 1e155, 1e155, 1e155, 0.0]])
    with pytest.raises(ValueError, match="too large"):
        iou_matrix(huge, huge)


def test_signed_angle_difference_turns_the_shorter_way():
    from loop_core.geometry import signed_angle_difference

    np.testing.assert_allclose(signed_angle_difference(0.1, 2 * np.pi - 0.1), 0.2, atol=1e-12)
    np.testing.assert_allclose(signed_angle_difference(2 * np.pi - 0.1, 0.1), -0.2, atol=1e-12)
    # modulo a half turn: a box turned over is the same box
    np.testing.assert_allclose(signed_angle_difference(np.pi + 0.3, 0.0, np.pi), 0.3, atol=1e-12)
    assert signed_angle_difference(np.pi / 2, 0.0, np.pi) == -np.pi / 2  # [-p/2, p/2)
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-10, 10, 100), rng.uniform(-10, 10, 100)
    d = signed_angle_difference(a, b)
    assert np.all((d >= -np.pi) & (d < np.pi))
    np.testing.assert_allclose(np.abs(d), geometry.angle_difference(a, b), atol=1e-9)
