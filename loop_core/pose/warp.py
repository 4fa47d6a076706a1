"""The similarity warp between a part's canonical frame (its template) and the image.

A template is a ``(Ht, Wt)`` float32 image of a part in its own frame: the heading along +x, the
top face a ``top_w x top_h`` rectangle centred in the template with a margin around it. Template
and image coordinates are continuous pixel coordinates (pixel centres at +0.5, the convention of
``loop_core.geometry``). A pose of the template in the image is the similarity

    x = A (u - u0) + t,   A = [[a, -b], [b, a]] = s R(theta)

with ``u0 = (Wt/2, Ht/2)`` the template's centre, ``t`` the part's centre in the image, ``s``
image pixels per template pixel and ``theta`` the heading (the OBB convention: clockwise on
screen, y down). A parameter vector is ``p = (a, b, tx, ty)``.
"""

from __future__ import annotations

import cv2
import numpy as np


def params_from_obb(obb: np.ndarray, top_w: float) -> np.ndarray:
    """``(5,)`` OBB ``(cx, cy, w, h, theta)`` -> ``(4,)`` params ``(a, b, tx, ty)``; the scale is
    ``w / top_w`` (the OBB's length over the template's top-face length)."""
    cx, cy, w, _, theta = (float(v) for v in obb)
    s = w / float(top_w)
    return np.array([s * np.cos(theta), s * np.sin(theta), cx, cy])


def obb_from_params(p: np.ndarray, top_w: float, top_h: float) -> np.ndarray:
    """``(4,)`` params -> ``(5,)`` OBB of the template's top face (theta in ``[0, 2*pi)``)."""
    a, b, tx, ty = (float(v) for v in p)
    s = float(np.hypot(a, b))
    theta = float(np.mod(np.arctan2(b, a), 2.0 * np.pi))
    return np.array([tx, ty, s * top_w, s * top_h, theta])


def with_heading(p: np.ndarray, delta: float) -> np.ndarray:
    """``p`` turned by ``delta`` radians about its own centre (same scale and centre)."""
    a, b, tx, ty = p
    c, s = np.cos(delta), np.sin(delta)
    return np.array([a * c - b * s, a * s + b * c, tx, ty])


def sampling_matrix(p: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The ``(2, 3)`` matrix that ``cv2.warpAffine(..., flags=WARP_INVERSE_MAP)`` needs to sample
    the image at the template's pixels (``size = (Wt, Ht)``): template pixel index -> image pixel
    index, both with pixel centres at integers as OpenCV counts them."""
    a, b, tx, ty = p
    wt, ht = size
    A = np.array([[a, -b], [b, a]])
    # index j has centre j + 0.5 in continuous coordinates, on both sides
    offset = A @ (np.array([0.5 - wt / 2.0, 0.5 - ht / 2.0])) + np.array([tx, ty]) - 0.5
    return np.hstack([A, offset[:, None]])


def sample(image: np.ndarray, p: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The image seen through the template's frame: ``(Ht, Wt)`` float32 (bilinear; pixels that
    fall outside the image replicate its border)."""
    return cv2.warpAffine(image, sampling_matrix(p, size), size,
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def compose(p: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``p`` after an incremental similarity ``delta = (da, db, dtx, dty)`` in template
    coordinates: ``W_new(u) = W_p(u0 + D (u - u0) + dt)`` with ``D = [[1+da, -db], [db, 1+da]]``."""
    a, b, tx, ty = p
    da, db, dtx, dty = delta
    A = np.array([[a, -b], [b, a]])
    D = np.array([[1.0 + da, -db], [db, 1.0 + da]])
    An = A @ D
    t = np.array([tx, ty]) + A @ np.array([dtx, dty])
    return np.array([An[0, 0], An[1, 0], t[0], t[1]])
