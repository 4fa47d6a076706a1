"""Oriented-box geometry: the one place where LOOP's angle convention lives.

Convention (docs/architecture.md states it too), pinned here once:

* An oriented box (OBB) is a float64 row ``(cx, cy, w, h, theta)``; many boxes are ``(N, 5)``.
* Pixel coordinates, x to the right, y **down**.
* ``theta`` is the angle of the first edge ``p0 -> p1`` measured from the image x axis with
  ``atan2(vy, vx)``, normalised to ``[0, 2*pi)``. Because y points down, a positive theta turns
  **clockwise on screen** (the paper's equation (1)).
* ``w = |p1 - p0|`` (length along the heading), ``h = |p3 - p0|``.
* Corners, clockwise on screen: ``p_i = c + R(theta) @ d_i`` with ``R = [[cos, -sin], [sin, cos]]``
  and ``d = (-w/2,-h/2), (w/2,-h/2), (w/2,h/2), (-w/2,h/2)``. At theta = 0, p0 is top-left and p1
  top-right.
* An axis-aligned box (AABB) is ``(x1, y1, x2, y2)`` floats: the tight hull of the four corners.

All functions are pure and vectorised over the leading axis; shapes are in the docstrings.

Non-finite input: the elementwise primitives (``obb_to_corners``, ``corners_to_obb``,
``obb_to_aabb``, ``normalize_angle``, ``transform_obbs``) keep IEEE semantics on purpose, like
NumPy and torchvision: a row with NaN gives a NaN row and leaves the other rows exact, with no
check on the hot path. NaN never gets that far from a file: every dataset reader refuses it at
its file and line. The metrics (``iou_matrix``, ``oiou_matrix``, ``iou_pairs``, ``oiou_pairs``)
refuse non-finite boxes, negative sizes and coordinates or sizes beyond ``MAX_COORD`` pixels
(their products would overflow), with a ``ValueError`` naming the row.
"""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi

# Unit-box corner offsets, in units of (w, h): the order p0, p1, p2, p3 of the convention.
_CORNER_SIGNS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def as_obbs(obb) -> np.ndarray:
    """Return ``obb`` as a float64 ``(N, 5)`` array (a single ``(5,)`` row becomes ``(1, 5)``)."""
    arr = np.asarray(obb, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 5)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise ValueError(f"expected OBBs of shape (N, 5), got {arr.shape}")
    return arr


def normalize_angle(theta, period: float | np.ndarray = TWO_PI) -> np.ndarray:
    """Wrap angles (radians) into ``[0, period)``; ``period`` may broadcast against ``theta``.

    A period of 0 (round objects) maps every angle to 0.
    """
    theta = np.asarray(theta, dtype=np.float64)
    period = np.asarray(period, dtype=np.float64)
    safe = np.where(period > 0, period, 1.0)
    out = np.mod(theta, safe)
    # np.mod can return `safe` itself for tiny negative inputs; fold it back to 0.
    out = np.where(out >= safe, 0.0, out)
    return np.where(period > 0, out, 0.0)


def angle_difference(a, b, period: float | np.ndarray = TWO_PI) -> np.ndarray:
    """Smallest absolute difference between angles ``a`` and ``b`` modulo ``period``.

    Result in ``[0, period/2]`` (radians); a period of 0 gives 0.
    """
    period = np.asarray(period, dtype=np.float64)
    d = normalize_angle(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64), period)
    return np.minimum(d, np.where(period > 0, period - d, 0.0))


def signed_angle_difference(a, b, period: float = TWO_PI) -> np.ndarray:
    """``a - b`` modulo ``period`` (> 0), in ``[-period/2, period/2)`` (radians): how far to
    turn ``b`` to reach ``a``, the shorter way."""
    half = 0.5 * float(period)
    return np.mod(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64) + half,
                  float(period)) - half


def rotation_matrices(theta) -> np.ndarray:
    """``R(theta) = [[cos, -sin], [sin, cos]]`` for each angle: ``(N,)`` -> ``(N, 2, 2)``."""
    theta = np.asarray(theta, dtype=np.float64).reshape(-1)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def obb_to_corners(obb) -> np.ndarray:
    """Corners of OBBs, clockwise on screen, p0 first: ``(N, 5)`` -> ``(N, 4, 2)`` pixels."""
    obb = as_obbs(obb)
    offsets = _CORNER_SIGNS[None, :, :] * obb[:, None, 2:4]  # (N, 4, 2)
    rot = rotation_matrices(obb[:, 4])  # (N, 2, 2)
    return obb[:, None, 0:2] + np.einsum("nij,nkj->nki", rot, offsets)


def corners_to_obb(corners) -> np.ndarray:
    """OBBs from four corners each: ``(N, 4, 2)`` -> ``(N, 5)``.

    The first edge ``p0 -> p1`` is the heading; ``w = |p1 - p0|``, ``h = |p3 - p0|``; the centre is
    the mean of the corners. A quadrilateral that is not exactly a rectangle (labelling noise) gets
    the rectangle of its mean edge lengths, centred on its centroid, along its first edge.
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.size == 0:
        return np.zeros((0, 5))
    if corners.ndim == 2:
        corners = corners[None]
    if corners.shape[1:] != (4, 2):
        raise ValueError(f"expected corners of shape (N, 4, 2), got {corners.shape}")
    p0, p1, p2, p3 = (corners[:, i] for i in range(4))
    centre = corners.mean(axis=1)
    w = 0.5 * (np.linalg.norm(p1 - p0, axis=1) + np.linalg.norm(p2 - p3, axis=1))
    h = 0.5 * (np.linalg.norm(p3 - p0, axis=1) + np.linalg.norm(p2 - p1, axis=1))
    heading = (p1 - p0) + (p2 - p3)
    theta = normalize_angle(np.arctan2(heading[:, 1], heading[:, 0]))
    return np.column_stack([centre, w, h, theta])


def obb_to_aabb(obb) -> np.ndarray:
    """Tight axis-aligned hull ``(x1, y1, x2, y2)`` of each OBB: ``(N, 5)`` -> ``(N, 4)``."""
    obb = as_obbs(obb)
    c, s = np.abs(np.cos(obb[:, 4])), np.abs(np.sin(obb[:, 4]))
    half_w = 0.5 * (obb[:, 2] * c + obb[:, 3] * s)
    half_h = 0.5 * (obb[:, 2] * s + obb[:, 3] * c)
    return np.column_stack(
        [obb[:, 0] - half_w, obb[:, 1] - half_h, obb[:, 0] + half_w, obb[:, 1] + half_h]
    )


def transform_obbs(obb, matrix) -> np.ndarray:
    """Apply a 2x3 similarity ``[sR | t]`` (pixels) to OBBs: ``(N, 5)`` -> ``(N, 5)``.

    The centre maps as a point, sizes scale by ``s``, and theta turns by the rotation's angle
    (measured with the same ``atan2`` convention), so the heading is carried along. Only the
    similarity part of ``matrix`` is used for the sizes (``s = sqrt(|det|)``).
    """
    obb = as_obbs(obb)
    m = np.asarray(matrix, dtype=np.float64).reshape(2, 3)
    centre = obb[:, 0:2] @ m[:, :2].T + m[:, 2]
    scale = np.sqrt(abs(np.linalg.det(m[:, :2])))
    turn = np.arctan2(m[1, 0], m[0, 0])
    theta = normalize_angle(obb[:, 4] + turn)
    return np.column_stack([centre, obb[:, 2:4] * scale, theta])


# --------------------------------------------------------------------------------------------
# Exact IoU of oriented boxes (convex polygon intersection, no rasterisation)
# --------------------------------------------------------------------------------------------

# Pairs clipped per vectorised step (bounds the temporaries; ~8k pairs is also the fastest).
_PAIR_CHUNK = 8192
# Cells of the (N, M) AABB-overlap mask built per step.
_MASK_CELLS = 1 << 20
# Relative tolerance (in units of the pair's size) within which a vertex lies on a clipping line.
_REL_TOL = 1e-10
# Relative tolerance (of the pair's summed |coordinates| and sizes) within which two boxes touch.
_TOUCH_TOL = 1e-9


#: Largest centre coordinate or size (pixels) the metrics accept: beyond it, the products of
#: the polygon clipping lose all precision long before they overflow (1e155 gave 0 and warnings).
MAX_COORD = 1e9


def _checked_obbs(obb, name: str) -> np.ndarray:
    """``as_obbs`` plus the checks every metric needs: finite values, non-negative sizes,
    coordinates and sizes within ``MAX_COORD``."""
    arr = as_obbs(obb)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name}: row {bad} is not finite ({arr[bad].tolist()}); "
                         "drop or repair boxes with NaN/inf before computing IoU")
    if len(arr) and np.abs(arr[:, :4]).max() > MAX_COORD:
        bad = int(np.flatnonzero((np.abs(arr[:, :4]) > MAX_COORD).any(axis=1))[0])
        raise ValueError(f"{name}: row {bad} is too large ({arr[bad].tolist()}); centres and "
                         f"sizes must be within {MAX_COORD:g} pixels")
    if (arr[:, 2:4] < 0).any():
        bad = int(np.flatnonzero((arr[:, 2:4] < 0).any(axis=1))[0])
        raise ValueError(f"{name}: row {bad} has a negative width or height ({arr[bad].tolist()}); "
                         "sizes must be >= 0")
    return arr


def obb_area(obb) -> np.ndarray:
    """Area ``w * h`` of each OBB: ``(N, 5)`` -> ``(N,)`` square pixels."""
    obb = as_obbs(obb)
    return obb[:, 2] * obb[:, 3]


def _intersection_area(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Exact area of the intersection of paired convex quadrilaterals.

    :param ca: ``(P, 4, 2)`` corners of the first polygons, counter-clockwise in (x, y) maths
        orientation (which is clockwise on a y-down screen: the order of :func:`obb_to_corners`).
    :param cb: ``(P, 4, 2)`` corners of the second polygons, same order (the clipping polygons).
    :returns: ``(P,)`` intersection areas (square pixels), >= 0.

    Sutherland-Hodgman clipping, vectorised over the pairs: A is clipped by the four half-planes
    of B in turn; a convex polygon gains at most one vertex per clip, so the vertex buffers have
    fixed widths 4, 5, 6, 7, 8 and are compacted with a cumulative sum (no sort). The area is the
    shoelace formula of the result. Coordinates are taken relative to A's centre (precision), and
    a vertex within ``1e-10`` of the pair's size of a clipping line counts as on it (inside, no
    crossing emitted), so coincident corners and collinear edges (identical, contained, touching
    boxes) neither lose nor double area and rounding noise cannot create spurious crossings.
    """
    origin = ca.mean(axis=1, keepdims=True)
    ca = ca - origin
    cb = cb - origin
    n_pairs = len(ca)
    scale = np.maximum(np.abs(ca).max(axis=(1, 2)), np.abs(cb).max(axis=(1, 2)))  # (P,)
    qx, qy = cb[..., 0], cb[..., 1]  # (P, 4) clipping polygon
    ex, ey = np.roll(qx, -1, axis=1) - qx, np.roll(qy, -1, axis=1) - qy  # edge j: q_j -> q_j+1
    tol = _REL_TOL * scale[:, None] * np.hypot(ex, ey)  # (P, 4), units of d below
    xs, ys = ca[..., 0], ca[..., 1]  # (P, K) subject polygon, K = buffer width
    count = np.full(n_pairs, 4)
    rows = np.arange(n_pairs)[:, None]
    for j in range(4):
        width = xs.shape[1]
        k = np.arange(width)[None, :]
        valid = k < count[:, None]
        # d > 0: strictly inside edge j's half-plane (left of q_j -> q_j+1 in maths orientation).
        d = ex[:, j, None] * (ys - qy[:, j, None]) - ey[:, j, None] * (xs - qx[:, j, None])
        d = np.where(np.abs(d) <= tol[:, j, None], 0.0, d)
        nxt = np.where(k + 1 < count[:, None], k + 1, 0)
        d_next = np.take_along_axis(d, nxt, axis=1)
        x_next = np.take_along_axis(xs, nxt, axis=1)
        y_next = np.take_along_axis(ys, nxt, axis=1)
        keep = valid & (d >= 0)
        crossing = valid & (((d > 0) & (d_next < 0)) | ((d < 0) & (d_next > 0)))
        t = np.divide(d, d - d_next, out=np.zeros_like(d), where=crossing)
        # Slot 2k holds vertex k if kept, slot 2k+1 the crossing of edge k -> k+1 if any.
        emit = np.stack([keep, crossing], axis=2).reshape(n_pairs, 2 * width)
        vx = np.stack([xs, xs + t * (x_next - xs)], axis=2).reshape(n_pairs, 2 * width)
        vy = np.stack([ys, ys + t * (y_next - ys)], axis=2).reshape(n_pairs, 2 * width)
        cap = width + 1
        pos = np.where(emit, np.minimum(np.cumsum(emit, axis=1) - 1, cap), cap)  # cap = bin
        new_x = np.zeros((n_pairs, cap + 1))
        new_y = np.zeros((n_pairs, cap + 1))
        new_x[rows, pos] = vx
        new_y[rows, pos] = vy
        xs, ys = new_x[:, :cap], new_y[:, :cap]
        count = np.minimum(emit.sum(axis=1), cap)
    k = np.arange(xs.shape[1])[None, :]
    nxt = np.where(k + 1 < count[:, None], k + 1, 0)
    x_next = np.take_along_axis(xs, nxt, axis=1)
    y_next = np.take_along_axis(ys, nxt, axis=1)
    area = 0.5 * np.where(k < count[:, None], xs * y_next - ys * x_next, 0.0).sum(axis=1)
    return np.where(count >= 3, np.maximum(area, 0.0), 0.0)


def _indexed_iou(ca, cb, area_a, area_b, ii, jj, out) -> None:
    """Write into ``out[k]`` the IoU of polygon ``ii[k]`` of ``ca`` with ``jj[k]`` of ``cb``.

    :param ca: ``(N, 4, 2)`` corners; :param cb: ``(M, 4, 2)`` corners;
    :param area_a: ``(N,)``, :param area_b: ``(M,)`` areas; :param ii, jj: ``(P,)`` indices;
    :param out: ``(P,)`` float64 output. Pairs are gathered and clipped ``_PAIR_CHUNK`` at a
        time, so the temporaries stay bounded whatever ``P`` is; an empty union gives 0.
    """
    for start in range(0, len(ii), _PAIR_CHUNK):
        ia, ib = ii[start:start + _PAIR_CHUNK], jj[start:start + _PAIR_CHUNK]
        aa, ab = area_a[ia], area_b[ib]
        inter = np.minimum(_intersection_area(ca[ia], cb[ib]), np.minimum(aa, ab))
        union = aa + ab - inter
        out[start:start + len(ia)] = np.divide(inter, union, out=np.zeros_like(inter),
                                               where=union > 0)


def iou_matrix(a, b) -> np.ndarray:
    """Exact IoU of every OBB of ``a`` with every OBB of ``b``: ``(N,5), (M,5) -> (N,M)`` float64.

    The intersection is computed by exact convex-polygon clipping (no rasterisation). Only pairs
    whose axis-aligned hulls overlap with positive area are clipped (others are 0), a block of
    rows and a chunk of pairs at a time, so the temporaries stay bounded (a few tens of MB) for
    large inputs. Degenerate boxes (zero width or height) and pairs with an empty union give 0,
    never NaN or a warning; empty inputs give an ``(N, 0)`` or ``(0, M)`` array.

    :raises ValueError: wrong shapes, non-finite values or negative sizes.
    """
    a = _checked_obbs(a, "iou_matrix(a)")
    b = _checked_obbs(b, "iou_matrix(b)")
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    box_a, box_b = obb_to_aabb(a), obb_to_aabb(b)
    area_a, area_b = obb_area(a), obb_area(b)
    live_a, live_b = area_a > 0, area_b > 0
    ca, cb = obb_to_corners(a), obb_to_corners(b)
    step = max(1, _MASK_CELLS // len(b))
    for start in range(0, len(a), step):
        ra = box_a[start:start + step]
        cand = ((ra[:, None, 0] < box_b[None, :, 2]) & (box_b[None, :, 0] < ra[:, None, 2])
                & (ra[:, None, 1] < box_b[None, :, 3]) & (box_b[None, :, 1] < ra[:, None, 3])
                & live_a[start:start + step, None] & live_b[None, :])
        ii, jj = np.nonzero(cand)
        if len(ii):
            ii += start
            vals = np.empty(len(ii))
            _indexed_iou(ca, cb, area_a, area_b, ii, jj, vals)
            out[ii, jj] = vals
    return out


def overlap_matrix(a, b) -> np.ndarray:
    """Whether each OBB of ``a`` overlaps each OBB of ``b`` with positive area:
    ``(N,5), (M,5) -> (N,M)`` bool, the same answer as ``iou_matrix(a, b) > 0`` at a fraction of
    its cost (no clipping).

    Separating axes: two rectangles have disjoint interiors exactly when their projections onto
    one of the four edge directions are at least their half-extents apart, and the projection of
    a rectangle with half-sizes ``(w/2, h/2)`` and axes ``(u, v)`` onto ``n`` is its centre's
    ``+- (w/2 |u.n| + h/2 |v.n|)``. Touching boxes (a shared edge or corner, to within
    ``1e-9`` of the pair's coordinates and sizes) and degenerate boxes (zero width or height) do
    not overlap.

    :raises ValueError: wrong shapes, non-finite values or negative sizes.
    """
    a = _checked_obbs(a, "overlap_matrix(a)")
    b = _checked_obbs(b, "overlap_matrix(b)")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=bool)
    ua = np.stack([np.cos(a[:, 4]), np.sin(a[:, 4])], axis=1)  # (N, 2) width direction
    ub = np.stack([np.cos(b[:, 4]), np.sin(b[:, 4])], axis=1)  # (M, 2)
    va, vb = np.stack([-ua[:, 1], ua[:, 0]], axis=1), np.stack([-ub[:, 1], ub[:, 0]], axis=1)
    d = b[None, :, :2] - a[:, None, :2]  # (N, M, 2) centre to centre
    # a contact within rounding of the coordinates is a touch, not an overlap (as in iou_matrix)
    mag_a, mag_b = np.abs(a[:, :4]).sum(1), np.abs(b[:, :4]).sum(1)
    tol = _TOUCH_TOL * (mag_a[:, None] + mag_b[None, :])
    apart = np.zeros((len(a), len(b)), dtype=bool)
    for n, on_a in ((ua, True), (va, True), (ub, False), (vb, False)):
        n = n[:, None, :] if on_a else n[None, :, :]  # (N, 1, 2) or (1, M, 2)
        reach_a = 0.5 * (a[:, None, 2] * np.abs((ua[:, None, :] * n).sum(-1))
                         + a[:, None, 3] * np.abs((va[:, None, :] * n).sum(-1)))
        reach_b = 0.5 * (b[None, :, 2] * np.abs((ub[None, :, :] * n).sum(-1))
                         + b[None, :, 3] * np.abs((vb[None, :, :] * n).sum(-1)))
        apart |= np.abs((d * n).sum(-1)) >= reach_a + reach_b - tol
    live = (obb_area(a) > 0)[:, None] & (obb_area(b) > 0)[None, :]
    return ~apart & live


def iou_pairs(a, b) -> np.ndarray:
    """Exact IoU of paired OBBs (row ``i`` of ``a`` with row ``i`` of ``b``): ``(N,5),(N,5)->(N,)``.

    Same algorithm and guarantees as :func:`iou_matrix` (degenerate boxes give 0, never NaN).
    """
    a = _checked_obbs(a, "iou_pairs(a)")
    b = _checked_obbs(b, "iou_pairs(b)")
    if len(a) != len(b):
        raise ValueError(f"iou_pairs: a and b must have the same number of rows, "
                         f"got {len(a)} and {len(b)}")
    out = np.zeros(len(a))
    if len(a) == 0:
        return out
    box_a, box_b = obb_to_aabb(a), obb_to_aabb(b)
    area_a, area_b = obb_area(a), obb_area(b)
    cand = ((box_a[:, 0] < box_b[:, 2]) & (box_b[:, 0] < box_a[:, 2])
            & (box_a[:, 1] < box_b[:, 3]) & (box_b[:, 1] < box_a[:, 3])
            & (area_a > 0) & (area_b > 0))
    idx = np.flatnonzero(cand)
    if len(idx):
        vals = np.empty(len(idx))
        _indexed_iou(obb_to_corners(a), obb_to_corners(b), area_a, area_b, idx, idx, vals)
        out[idx] = vals
    return out


def _checked_period(period, n: int, name: str) -> np.ndarray:
    """A scalar or ``(n,)`` period (radians, >= 0) as a float64 ``(n,)`` array."""
    p = np.asarray(period, dtype=np.float64)
    if p.ndim == 0:
        p = np.full(n, float(p))
    elif p.shape != (n,):
        raise ValueError(f"{name}: period must be a scalar or have shape ({n},) (one per row "
                         f"of a), got shape {p.shape}")
    if not np.isfinite(p).all() or (p < 0).any():
        raise ValueError(f"{name}: period must be finite and >= 0 (0 = round class), got {p}")
    return p


def oiou_matrix(a, b, period=TWO_PI) -> np.ndarray:
    """Oriented IoU ``IoU * max(cos(dtheta), 0)``: ``(N,5), (M,5) -> (N,M)`` float64.

    ``dtheta`` is the heading difference reduced modulo ``period`` (radians), into
    ``[0, period/2]``. ``period`` is a scalar or an ``(N,)`` array, one per row of ``a`` (the class
    period ``2*pi/s`` of each ground truth); ``2*pi`` is the paper's raw OIoU, ``pi`` forgives a
    half turn, and 0 (a round class) applies no angle penalty.
    """
    a = _checked_obbs(a, "oiou_matrix(a)")
    b = _checked_obbs(b, "oiou_matrix(b)")
    p = _checked_period(period, len(a), "oiou_matrix")
    iou = iou_matrix(a, b)
    dtheta = angle_difference(a[:, 4, None], b[None, :, 4], p[:, None])
    return iou * np.maximum(np.cos(dtheta), 0.0)


def oiou_pairs(a, b, period=TWO_PI) -> np.ndarray:
    """Paired oriented IoU, row ``i`` of ``a`` with row ``i`` of ``b``: ``(N,5),(N,5) -> (N,)``.

    ``period`` as in :func:`oiou_matrix` (scalar or ``(N,)``).
    """
    a = _checked_obbs(a, "oiou_pairs(a)")
    b = _checked_obbs(b, "oiou_pairs(b)")
    p = _checked_period(period, len(a), "oiou_pairs")
    iou = iou_pairs(a, b)
    return iou * np.maximum(np.cos(angle_difference(a[:, 4], b[:, 4], p)), 0.0)


def aabb_iou_matrix(a, b) -> np.ndarray:
    """IoU of axis-aligned boxes: ``(N, 4), (M, 4) -> (N, M)`` xyxy (0 where the union is empty)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _obb_iou_above(obb: np.ndarray, threshold: float) -> np.ndarray:
    """``(N, N)`` bool, symmetric: whether the exact IoU of OBBs ``i`` and ``j`` (``(N, 5)``)
    exceeds ``threshold``. The intersection of two boxes lies in that of their axis-aligned
    hulls, so a pair whose hulls' overlap bounds its IoU at ``threshold`` or less is not clipped
    (the greedy NMS's usual case: most boxes are apart or barely touch); the others get
    :func:`iou_pairs`' exact IoU, the value :func:`iou_matrix` gives. Rows a block at a time, as
    :func:`iou_matrix` does.

    :raises ValueError: wrong shapes, non-finite values or negative sizes (as :func:`iou_matrix`).
    """
    obb = _checked_obbs(obb, "greedy_nms(boxes)")
    n = len(obb)
    over = np.zeros((n, n), dtype=bool)
    if n < 2 or threshold >= 1.0:  # no IoU exceeds 1
        return over
    hull, area = obb_to_aabb(obb), obb_area(obb)
    step = max(1, _MASK_CELLS // n)
    for start in range(0, n, step):
        ii, jj = np.nonzero(np.arange(start, min(n, start + step))[:, None] < np.arange(n)[None, :])
        ii += start
        low = np.maximum(hull[ii, :2], hull[jj, :2])
        high = np.minimum(hull[ii, 2:], hull[jj, 2:])
        inter = np.minimum(np.prod(np.clip(high - low, 0.0, None), axis=1),
                           np.minimum(area[ii], area[jj]))
        union = area[ii] + area[jj] - inter
        # the bound with a margin of rounding: a pair at the bound is clipped, never skipped
        maybe = (inter > threshold * union * (1.0 - 1e-9)) if threshold >= 0 else inter >= 0
        ii, jj = ii[maybe], jj[maybe]
        if len(ii):
            hit = iou_pairs(obb[ii], obb[jj]) > threshold
            over[ii[hit], jj[hit]] = True
            over[jj[hit], ii[hit]] = True
    return over


def greedy_nms(boxes, scores, iou_threshold: float, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """Greedy non-maximum suppression, LOOP's one: the highest score first, each kept box
    suppressing the boxes of its group that overlap it more than ``iou_threshold``.

    :param boxes: ``(N, 5)`` OBBs (exact polygon IoU, clipped only where the axis-aligned hulls
        allow more than ``iou_threshold``: :func:`_obb_iou_above`) or ``(N, 4)`` xyxy AABBs
        (:func:`aabb_iou_matrix`).
    :param scores: ``(N,)``; ties keep the input order.
    :param groups: ``(N,)`` ints (e.g. the class): boxes of different groups never suppress each
        other, and their overlaps are not computed; ``None``: one group.
    :return: ``keep``: indices of the kept boxes in descending score; ``owner`` ``(N,)``: for each
        box the index of the kept box that suppressed it (its own for a kept box).
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    n = len(scores)
    if boxes.ndim != 2 or boxes.shape[1] not in (4, 5) or len(boxes) != n:
        raise ValueError(f"greedy_nms: boxes (N, 5) OBBs or (N, 4) AABBs for {n} scores, "
                         f"got shape {boxes.shape}")
    oriented = boxes.shape[1] == 5
    order = np.argsort(-scores, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    groups = np.zeros(n, np.int64) if groups is None else np.asarray(groups).reshape(-1)
    owner = np.full(n, -1, dtype=np.int64)
    for g in np.unique(groups):
        members = np.flatnonzero(groups == g)
        members = members[np.argsort(rank[members])]
        if len(members) == 1:  # nothing to suppress (and no overlap to compute)
            owner[members[0]] = members[0]
            continue
        b = boxes[members]
        over = (_obb_iou_above(b, iou_threshold) if oriented
                else aabb_iou_matrix(b, b) > iou_threshold)
        for a, i in enumerate(members):
            if owner[i] >= 0:
                continue
            owner[i] = i
            victims = members[a + 1:][over[a, a + 1:] & (owner[members[a + 1:]] < 0)]
            owner[victims] = i
    keep = order[owner[order] == order]
    return keep.astype(np.int64), owner
