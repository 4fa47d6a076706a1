"""Line segments (``cv2.createLineSegmentDetector``) described by BOLD, for the shared pipeline."""

from __future__ import annotations

import cv2
import numpy as np

from loop_bold.descriptor import bold_descriptors
from loop_features.pipeline import Features


def orient_segments(segments: np.ndarray, gray: np.ndarray, samples: int = 7,
                    return_contrast: bool = False):
    """Orient segments so that the image gradient points to the left of ``start -> end``.

    "Left" is in the image frame (y down): ``cross(end - start, gradient) < 0``. The gradient
    (Sobel on ``gray`` smoothed with sigma 1, divided by 8: grey levels per pixel) is averaged
    over ``samples`` points along the segment's interior.

    :param segments: ``(N, 2, 2)`` endpoints; :param gray: ``(H, W)`` uint8 or float.
    :param return_contrast: also return the mean gradient component across each segment.
    :return: ``(N, 2, 2)`` with the endpoints swapped where needed (and ``(N,)`` contrasts).
    """
    segments = np.asarray(segments, np.float64).reshape(-1, 2, 2)
    if len(segments) == 0:
        return (segments, np.zeros(0)) if return_contrast else segments
    g = cv2.GaussianBlur(np.asarray(gray, np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    t = np.linspace(0.15, 0.85, samples)
    pts = segments[:, None, 0] + t[None, :, None] * (segments[:, None, 1] - segments[:, None, 0])
    h, w = g.shape
    xi = np.clip(np.round(pts[..., 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(pts[..., 1]).astype(int), 0, h - 1)
    mgx, mgy = gx[yi, xi].mean(1) / 8.0, gy[yi, xi].mean(1) / 8.0
    d = segments[:, 1] - segments[:, 0]
    cross = d[:, 0] * mgy - d[:, 1] * mgx
    flip = cross > 0
    out = segments.copy()
    out[flip] = out[flip][:, ::-1]
    if return_contrast:
        return out, np.abs(cross) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    return out


class BoldExtractor:
    """``extractor(image_bgr, mask) -> Features``: LSD segments, gradient-oriented, BOLD-described.

    Feature position is the segment midpoint, orientation the segment direction; BOLD has no
    scale (``has_scale = False``). With a mask (templates) only segments whose midpoint lies in
    the mask are kept, and they are each other's only neighbours.

    :param k_values: bunch sizes (nearest segments per descriptor).
    :param n_bins: bins per angle (12: 30 degrees).
    :param min_length: shortest segment kept, pixels.
    :param lsd_scale: LSD's image scale (OpenCV default 0.8).
    :param blur: Gaussian sigma applied before LSD (0: none).
    :param upscale: run LSD on the image enlarged by this factor (small parts give more and
        finer segments); coordinates are mapped back to the original pixels.
    :param min_contrast: drop segments whose mean gradient across them is below this (grey
        levels per pixel): faint table grain then stops polluting the parts' neighbourhoods.
    :param both_polarities: give every template a contrast-reversed twin (all segments turned
        by pi, descriptors recomputed), so a part is found whether it is brighter or darker
        than the table it lies on (BOLD's orientation follows the gradient's sign).
    """

    has_scale = False

    def __init__(self, k_values=(5, 10, 20), n_bins: int = 12, min_length: float = 8.0,
                 lsd_scale: float = 0.8, blur: float = 0.0, both_polarities: bool = True,
                 upscale: float = 1.0, min_contrast: float = 0.0):
        self.k_values = tuple(int(k) for k in k_values)
        if not self.k_values or min(self.k_values) < 1:
            raise ValueError(f"bold: k_values must be positive integers, got {k_values}")
        self.n_bins = int(n_bins)
        self.min_length = float(min_length)
        self.blur = float(blur)
        self.lsd_scale = float(lsd_scale)
        self.upscale = float(upscale)
        self.min_contrast = float(min_contrast)
        if self.upscale < 1:
            raise ValueError(f"bold: upscale must be >= 1, got {upscale}")
        self._lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD, self.lsd_scale)
        self.descriptor_size = len(self.k_values) * self.n_bins ** 2
        self.both_polarities = bool(both_polarities)

    def template_variants(self, features: Features) -> list[Features]:
        """The contrast-reversed twin of a template (empty when ``both_polarities`` is off)."""
        if not self.both_polarities or features.segments is None:
            return []
        seg = features.segments[:, ::-1].copy()
        return [self._features(seg)]

    def _features(self, seg: np.ndarray) -> Features:
        desc = bold_descriptors(seg, self.k_values, self.n_bins)
        d = seg[:, 1] - seg[:, 0]
        return Features(seg.mean(1), np.arctan2(d[:, 1], d[:, 0]), np.ones(len(seg)), desc, seg)

    def segments(self, gray: np.ndarray) -> np.ndarray:
        """Oriented LSD segments of a grey image, ``(N, 2, 2)``, at least ``min_length`` long."""
        src = cv2.GaussianBlur(gray, (0, 0), self.blur) if self.blur > 0 else gray
        f = self.upscale
        if f > 1:
            src = cv2.resize(src, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
        lines = self._lsd.detect(src)[0]
        if lines is None:
            return np.zeros((0, 2, 2))
        seg = lines.reshape(-1, 2, 2).astype(np.float64)
        if f > 1:  # pixel centres: enlarged u <-> original (u + 0.5) / f - 0.5
            seg = (seg + 0.5) / f - 0.5
        length = np.hypot(*(seg[:, 1] - seg[:, 0]).T)
        seg, contrast = orient_segments(seg[length >= self.min_length], gray,
                                        return_contrast=True)
        return seg[contrast >= self.min_contrast]

    def __call__(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """:param image: ``(H, W, 3)`` uint8 BGR; :param mask: optional ``(H, W)`` uint8."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        seg = self.segments(gray)
        if mask is not None and len(seg):
            mid = seg.mean(1)
            h, w = mask.shape
            xi = np.clip(np.round(mid[:, 0]).astype(int), 0, w - 1)
            yi = np.clip(np.round(mid[:, 1]).astype(int), 0, h - 1)
            seg = seg[mask[yi, xi] > 0]
        return self._features(seg)
