"""Mild camera nuisances applied to each rendered frame: exposure and white-balance drift, motion
blur, sensor noise and JPEG compression. All operate on BGR uint8 ``(H, W, 3)`` with OpenCV
kernels (no per-pixel Python), so a 640x480 frame costs about a millisecond plus the encoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class NuisanceConfig:
    """Amplitudes of the nuisances (0 turns one off).

    :param exposure: relative amplitude of the slow exposure drift (0.08 = +-8%).
    :param white_balance: relative amplitude of the per-channel gain drift.
    :param noise_sigma: standard deviation of the Gaussian sensor noise, in grey levels.
    :param motion_blur: probability that a frame is blurred along the camera motion.
    :param motion_blur_px: ``(lo, hi)`` length of the blur kernel in pixels.
    :param jpeg_quality: ``(lo, hi)`` JPEG quality drawn per frame (100 = near lossless).
    """

    exposure: float = 0.08
    white_balance: float = 0.04
    noise_sigma: float = 2.0
    motion_blur: float = 0.25
    motion_blur_px: tuple[float, float] = (1.5, 4.0)
    jpeg_quality: tuple[int, int] = (80, 95)


def drift(rng: np.random.Generator, n: int, amplitude: float, channels: int = 1) -> np.ndarray:
    """Smooth gains ``(n, channels)`` around 1 with relative amplitude ``amplitude``."""
    u = np.linspace(0, 1, n)[:, None]
    out = np.zeros((n, channels))
    for k in (1, 2, 3):
        f = rng.uniform(0.5, 1.5, channels) * k
        out += rng.normal(0, 1, channels) / k * np.sin(2 * np.pi * (f * u + rng.uniform(0, 1, channels)))
    return 1.0 + amplitude * np.clip(out / 1.5, -1, 1)


def noise_bank(rng: np.random.Generator, shape: tuple[int, int], sigma: float, count: int = 3,
               pad: int = 32) -> list[np.ndarray]:
    """``count`` int16 Gaussian noise fields ``(H+pad, W+pad, 3)``; a frame adds a random crop."""
    if sigma <= 0:
        return []
    h, w = shape
    return [np.round(rng.standard_normal((h + pad, w + pad, 3), dtype=np.float32) * sigma
                     ).astype(np.int16) for _ in range(count)]


def apply_gain(img: np.ndarray, gains_bgr) -> np.ndarray:
    """Per-channel gains (exposure times white balance), saturating."""
    m = np.zeros((3, 3), np.float32)
    np.fill_diagonal(m, np.asarray(gains_bgr, np.float32))
    return cv2.transform(img, m)


def motion_blur(img: np.ndarray, direction: float, length_px: float) -> np.ndarray:
    """Blur along ``direction`` (radians, image frame) with a line kernel ``length_px`` long."""
    k = int(np.ceil(length_px)) | 1
    kernel = np.zeros((k, k), np.float32)
    c = (k - 1) / 2
    d = 0.5 * (length_px - 1) * np.array([np.cos(direction), np.sin(direction)])
    p0, p1 = np.round((c - d) * 16).astype(int), np.round((c + d) * 16).astype(int)
    cv2.line(kernel, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1.0, 1, cv2.LINE_AA, 4)
    if kernel.sum() <= 0:
        return img
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def add_noise(img: np.ndarray, bank: list[np.ndarray], rng: np.random.Generator) -> np.ndarray:
    if not bank:
        return img
    field = bank[int(rng.integers(len(bank)))]
    h, w = img.shape[:2]
    pad_y, pad_x = field.shape[0] - h, field.shape[1] - w
    y, x = int(rng.integers(pad_y + 1)), int(rng.integers(pad_x + 1))
    return cv2.add(img, field[y:y + h, x:x + w], dtype=cv2.CV_8U)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV only fails on an empty image
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
