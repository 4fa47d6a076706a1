"""The box stage's geometry: a detection's oriented crop, and a box as deltas from another.

A crop is the image resampled in the frame of a start box ``(cx, cy, w, h, theta)``: its x axis
along the box's first edge (the heading), its y axis along the second, centred on the box; it
spans :func:`crop_extent` (the box with margins on both sides, wider across than along, since a
detector's widths are off more than its lengths), stretched to ``CROP_W x CROP_H`` pixels.

Deltas of a target box from a start, ``(dx, dy, dw, dh, dtheta)``: the centre's offset along
the start's two axes in units of its ``w`` and ``h``, the log of each side's ratio, and the
heading's difference modulo a half turn in ``[-pi/2, pi/2)`` (the box stage moves a box and
never turns its heading over: which end is the head stays the detector's and the pose stage's).
All functions take and return float64 arrays, angles in radians, pixels of the image.
"""

from __future__ import annotations

import cv2
import numpy as np

from loop_core.geometry import rotation_matrices, signed_angle_difference

#: Size of a crop, pixels (along the heading, across it).
CROP_W, CROP_H = 128, 64
#: A crop spans ``max(LENGTH_MARGIN * w, SIDE_FLOOR * h)`` along the heading and
#: ``max(WIDTH_MARGIN * h, SIDE_FLOOR * w)`` across it.
LENGTH_MARGIN, WIDTH_MARGIN, SIDE_FLOOR = 1.4, 2.6, 0.4
#: The largest delta one step applies, per component (a crop cannot see further than its edge).
MAX_STEP = np.array([0.35, 1.0, 0.5, 0.7, np.radians(25.0)])


def crop_extent(obb: np.ndarray) -> np.ndarray:
    """``(N, 5) -> (N, 2)``: the image pixels each start box's crop spans along its heading and
    across it."""
    obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
    w, h = np.abs(obb[:, 2]), np.abs(obb[:, 3])
    return np.stack([np.maximum(LENGTH_MARGIN * w, SIDE_FLOOR * h),
                     np.maximum(WIDTH_MARGIN * h, SIDE_FLOOR * w)], axis=1)


def crop_matrices(obb: np.ndarray) -> np.ndarray:
    """``(N, 5) -> (N, 2, 3)``: for each start box, the affine map from its crop's pixel
    coordinates to the image's (what ``cv2.warpAffine`` takes with ``WARP_INVERSE_MAP``)."""
    obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
    # columns: the image step per crop pixel along the crop's x (the heading) and its y
    linear = rotation_matrices(obb[:, 4]) * (crop_extent(obb) / [CROP_W, CROP_H])[:, None, :]
    origin = obb[:, :2] - linear @ np.array([CROP_W / 2 - 0.5, CROP_H / 2 - 0.5])
    return np.concatenate([linear, origin[:, :, None]], axis=2)


def crops(image: np.ndarray, obb: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 (or float32) image, ``(N, 5)`` start boxes -> ``(N, CROP_H, CROP_W,
    3)`` float32 crops (the image's border repeated where a crop leaves it). Interpolated in
    float, not rounded to uint8: a crop moved by a thousandth of a pixel changes by as little
    (rounded, an ONNX graph's boxes 3e-4 px off PyTorch's came out of the box stage 0.025 px off)."""
    image = np.asarray(image, dtype=np.float32)
    out = np.empty((len(obb), CROP_H, CROP_W, image.shape[2]), dtype=np.float32)
    for k, matrix in enumerate(crop_matrices(obb)):
        out[k] = cv2.warpAffine(image, matrix, (CROP_W, CROP_H),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE)
    return out


def _axes(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N,)`` headings -> the ``(N, 2)`` unit vectors along them and across them."""
    rotation = rotation_matrices(theta)
    return rotation[:, :, 0], rotation[:, :, 1]


def encode(start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``(N, 5), (N, 5) -> (N, 5)``: the deltas of each target box from its start box."""
    start = np.asarray(start, dtype=np.float64).reshape(-1, 5)
    target = np.asarray(target, dtype=np.float64).reshape(-1, 5)
    u, v = _axes(start[:, 4])
    shift = target[:, :2] - start[:, :2]
    return np.stack([np.sum(shift * u, axis=1) / start[:, 2],
                     np.sum(shift * v, axis=1) / start[:, 3],
                     np.log(target[:, 2] / start[:, 2]),
                     np.log(target[:, 3] / start[:, 3]),
                     signed_angle_difference(target[:, 4], start[:, 4], np.pi)], axis=1)


def decode(start: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """The inverse of :func:`encode`: ``(N, 5) start boxes, (N, 5) deltas -> (N, 5) boxes``
    (each delta clipped to :data:`MAX_STEP` first)."""
    start = np.asarray(start, dtype=np.float64).reshape(-1, 5)
    d = np.clip(np.asarray(deltas, dtype=np.float64).reshape(-1, 5), -MAX_STEP, MAX_STEP)
    u, v = _axes(start[:, 4])
    centre = (start[:, :2] + u * (d[:, 0] * start[:, 2])[:, None]
              + v * (d[:, 1] * start[:, 3])[:, None])
    return np.concatenate([centre, start[:, 2:3] * np.exp(d[:, 2:3]),
                           start[:, 3:4] * np.exp(d[:, 3:4]), start[:, 4:5] + d[:, 4:5]], axis=1)


#: The spread of the start boxes the stage learns from, at its middle scale: heading (radians),
#: centre along and across (fractions of the true box's w, h), log length and log width, and
#: the mean of the log width (a detector's boxes of thin parts run wide).
JITTER = {"theta": np.radians(6.0), "along": 0.08, "across": 0.3, "log_w": 0.12,
          "log_h": 0.25, "log_h_mean": 0.1, "log_w_mean": -0.03}
#: The scales the spread is drawn at, equally often (tight, as measured, loose).
JITTER_SCALES = (0.5, 1.0, 1.6)


def jitter(obb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(N, 5)`` true boxes -> ``(N, 5)`` start boxes around them, as a detector places them
    (:data:`JITTER`); half of them with the heading turned over (a detector's heading may point
    either way)."""
    obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
    n = len(obb)
    s = rng.choice(JITTER_SCALES, n)
    out = obb.copy()
    out[:, 4] = obb[:, 4] + rng.normal(0, JITTER["theta"] * s)
    out[:, 2] = obb[:, 2] * np.exp(rng.normal(JITTER["log_w_mean"], JITTER["log_w"] * s))
    out[:, 3] = obb[:, 3] * np.exp(rng.normal(JITTER["log_h_mean"], JITTER["log_h"] * s))
    u, v = _axes(out[:, 4])
    out[:, :2] = (obb[:, :2] + u * (rng.normal(0, JITTER["along"] * s) * obb[:, 2])[:, None]
                  + v * (rng.normal(0, JITTER["across"] * s) * obb[:, 3])[:, None])
    out[:, 4] += np.where(rng.random(n) < 0.5, np.pi, 0.0)
    return out


#: What mirroring a crop does to its deltas: left-right (``x``), top-bottom (``y``), both.
MIRROR_SIGNS = {"x": np.array([-1.0, 1, 1, 1, -1]), "y": np.array([1.0, -1, 1, 1, -1]),
                "xy": np.array([-1.0, -1, 1, 1, 1])}
