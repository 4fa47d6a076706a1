"""Checkerboard views by the generator's camera (:class:`loop_core.synth.camera.Camera`), with an
optional radial lens distortion: known-truth images for ``loop calibrate``'s tests and docs.

The board lies on the table plane (height 0) with its first inner corner at the table's
``origin_mm`` and its rows along the table's ``x``; its squares alternate black and white, with
one white square's margin around it, on a grey table.
"""

from __future__ import annotations

import cv2
import numpy as np

from loop_core.synth.camera import Camera

#: board pixels per millimetre of the flat drawing warped into each view
DRAW_PX_PER_MM = 4.0


def board_drawing(cols: int, rows: int, square_mm: float, px_per_mm: float = DRAW_PX_PER_MM
                  ) -> tuple[np.ndarray, float]:
    """The flat board (``uint8`` grey) of ``cols x rows`` inner corners with a one-square white
    margin, and the mm of its top-left corner relative to the first inner corner (both axes)."""
    squares_x, squares_y = cols + 1, rows + 1
    s = square_mm * px_per_mm
    margin = s
    w, h = int(round(squares_x * s + 2 * margin)), int(round(squares_y * s + 2 * margin))
    img = np.full((h, w), 255, np.uint8)
    for j in range(squares_y):
        for i in range(squares_x):
            if (i + j) % 2 == 0:
                x0, y0 = margin + i * s, margin + j * s
                img[int(round(y0)):int(round(y0 + s)), int(round(x0)):int(round(x0 + s))] = 0
    return img, -(square_mm + square_mm)  # margin + the first square, before the first corner


def render_board(camera: Camera, cols: int, rows: int, square_mm: float,
                 origin_mm: tuple[float, float] = (0.0, 0.0), table_grey: int = 120,
                 k1: float = 0.0, noise_sd: float = 1.0, seed: int = 0) -> np.ndarray:
    """A grey ``uint8`` view ``(camera.height, camera.width)`` of the board on the table.

    :param k1: radial distortion (OpenCV's ``k1``) of the lens that took the view: the view is
        the undistorted rendering resampled through ``dist = (k1, 0, 0, 0)``.
    :param noise_sd: Gaussian sensor noise, grey levels.
    """
    drawing, start = board_drawing(cols, rows, square_mm)
    drawing = cv2.GaussianBlur(drawing, (0, 0), 1.2)  # against aliasing in the minifying warp
    s = DRAW_PX_PER_MM
    # drawing pixel (OpenCV centre convention) -> table mm -> image (LOOP continuous) -> OpenCV
    from_drawing = np.array([[1 / s, 0, 0.5 / s + start + origin_mm[0]],
                             [0, 1 / s, 0.5 / s + start + origin_mm[1]], [0, 0, 1.0]])
    to_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])
    h = to_cv @ camera.plane_to_image(0.0) @ from_drawing
    size = (camera.width, camera.height)
    board = cv2.warpPerspective(drawing.astype(np.float32), h, size, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    view = np.where(board < 0, float(table_grey), board)
    if k1:
        K = camera.K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        dist = np.array([k1, 0.0, 0.0, 0.0])
        # every pixel of the distorted view looks up where the ideal lens would have seen it
        ys, xs = np.mgrid[0:camera.height, 0:camera.width].astype(np.float32)
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        ideal = cv2.undistortPointsIter(pts, K, dist, None, K, (cv2.TERM_CRITERIA_COUNT
                                                                | cv2.TERM_CRITERIA_EPS, 30, 1e-6))
        ideal = ideal.reshape(camera.height, camera.width, 2)
        view = cv2.remap(view.astype(np.float32), ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    rng = np.random.default_rng(seed)
    view = view + rng.normal(0.0, noise_sd, view.shape)
    return np.clip(np.round(view), 0, 255).astype(np.uint8)


def distort(points: np.ndarray, camera: Camera, k1: float) -> np.ndarray:
    """Where the lens of :func:`render_board` puts ideal image points ``(N, 2)`` (LOOP pixels)."""
    if not k1:
        return np.asarray(points, np.float64)
    K = camera.K
    p = (np.asarray(points, np.float64) - 0.5 - [K[0, 2] - 0.5, K[1, 2] - 0.5]) / [K[0, 0], K[1, 1]]
    r2 = np.sum(p * p, axis=1, keepdims=True)
    q = p * (1 + k1 * r2)
    return q * [K[0, 0], K[1, 1]] + [K[0, 2] - 0.5, K[1, 2] - 0.5] + 0.5


def calibration_views(camera: Camera, cols: int, rows: int, square_mm: float, n: int = 12,
                      k1: float = 0.0, seed: int = 0) -> list[np.ndarray]:
    """``n`` views of the board, the camera tilted (up to 0.35 rad), turned and moved
    differently in each so that the board is seen all over the image, as a person takes
    calibration images."""
    from loop_core.synth.camera import project

    rng = np.random.default_rng(seed)
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2])
    out = []
    for k in range(n):
        tilt = tuple(float(t) for t in rng.uniform(-0.35, 0.35, 2))
        view = camera.with_pose(tilt=tilt, yaw=float(rng.uniform(-0.4, 0.4)),
                                height_mm=camera.height_mm * float(rng.uniform(0.85, 1.15)))
        # move the camera until the board's centre is seen near the image's (a tilted camera
        # looks away from the point under it)
        # the board seen all over the image, as a calibration wants (the lens model is only
        # measured where the board has been)
        aim = np.array([view.width, view.height]) * (0.5 + rng.uniform(-0.22, 0.22, 2))
        for _ in range(3):
            seen = project(view.image_to_plane(0.0), aim)
            view = view.with_pose(x_mm=view.x_mm + float(centre[0] - seen[0]),
                                  y_mm=view.y_mm + float(centre[1] - seen[1]))
        out.append(render_board(view, cols, rows, square_mm, k1=k1, seed=seed * 1000 + k))
    return out
