"""Training augmentation for oriented labels: pure functions over an image and its OBBs.

Rotation is the augmentation that matters for LOOP: turning the image by a random angle, with the
OBBs turned alike, gives every angle bin examples from few frames (the bin is recomputed from the
new heading by the codec afterwards). Scale and photometric jitter are mild. No flips: a mirrored
part does not exist on the table, and flipping would swap clockwise and counter-clockwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from loop_core.geometry import as_obbs, iou_pairs, transform_obbs


@dataclass
class AugmentConfig:
    """Options (``train.augment`` in ``conf/train/*.yaml``).

    :param rotate: turn each sample by an angle drawn uniformly from ``[0, 360)`` degrees.
    :param rotate_prob: probability that a sample is rotated at all.
    :param scale: ``(low, high)`` uniform zoom about the image centre.
    :param translate: maximal shift as a fraction of the image size.
    :param brightness: maximal additive brightness change (0..255 scale).
    :param contrast: maximal relative contrast change.
    :param saturation: maximal relative saturation change.
    :param hue: maximal hue shift in OpenCV hue units (0..180).
    :param min_visibility: instances less visible than this after the warp are dropped.
    """

    rotate: bool = True
    rotate_prob: float = 1.0
    scale: tuple[float, float] = (0.8, 1.2)
    translate: float = 0.05
    brightness: float = 25.0
    contrast: float = 0.2
    saturation: float = 0.3
    hue: float = 4.0
    min_visibility: float = 0.6


def random_similarity(rng: np.random.Generator, width: int, height: int,
                      cfg: AugmentConfig) -> np.ndarray:
    """A 2x3 similarity about the image centre: random turn, zoom and shift."""
    angle = rng.uniform(0.0, 360.0) if cfg.rotate and rng.random() < cfg.rotate_prob else 0.0
    scale = rng.uniform(*cfg.scale)
    matrix = cv2.getRotationMatrix2D((width / 2.0, height / 2.0), angle, scale)
    matrix[:, 2] += rng.uniform(-cfg.translate, cfg.translate, 2) * (width, height)
    return matrix


def visible_fraction(obb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Fraction of each OBB's area that lies inside the image ``[0,W]x[0,H]``: ``(N,5) -> (N,)``."""
    obb = as_obbs(obb)
    if len(obb) == 0:
        return np.zeros(0)
    frame = np.tile([width / 2.0, height / 2.0, float(width), float(height), 0.0], (len(obb), 1))
    iou = iou_pairs(obb, frame)
    area_box = obb[:, 2] * obb[:, 3]
    inter = iou / (1.0 + iou) * (area_box + width * height)
    return np.divide(inter, area_box, out=np.zeros_like(inter), where=area_box > 0)


def warp_sample(image: np.ndarray, obb: np.ndarray, matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warp an image (HxWx3, same size out) and its OBBs by a 2x3 similarity.

    The border is replicated, not mirrored (a mirror would create mirrored parts).
    """
    h, w = image.shape[:2]
    warped = cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    return warped, transform_obbs(obb, matrix)


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter of a BGR uint8 image."""
    out = image.astype(np.float32)
    out = (out - 128.0) * (1.0 + rng.uniform(-cfg.contrast, cfg.contrast)) + 128.0
    out += rng.uniform(-cfg.brightness, cfg.brightness)
    out = np.clip(out, 0, 255).astype(np.uint8)
    if cfg.saturation or cfg.hue:
        hsv = cv2.cvtColor(out, cv2.COLOR_BGR2HSV).astype(np.float32)
        hsv[..., 0] = np.mod(hsv[..., 0] + rng.uniform(-cfg.hue, cfg.hue), 180.0)
        hsv[..., 1] *= 1.0 + rng.uniform(-cfg.saturation, cfg.saturation)
        out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2BGR)
    return out


def augment(image: np.ndarray, obb: np.ndarray, cls: np.ndarray, rng: np.random.Generator,
            cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One augmented sample: ``(HxWx3 uint8, (N,5), (N,))`` -> the same, instances filtered."""
    h, w = image.shape[:2]
    matrix = random_similarity(rng, w, h, cfg)
    image, obb = warp_sample(image, obb, matrix)
    keep = visible_fraction(obb, w, h) >= cfg.min_visibility
    return photometric(image, rng, cfg), obb[keep], np.asarray(cls)[keep]
