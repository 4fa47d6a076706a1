"""Oriented-box geometry: the one place where LOOP's angle convention lives.

Convention (DESIGN.md section 1), pinned here once:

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
