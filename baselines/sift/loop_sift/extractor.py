"""SIFT features (``cv2.SIFT_create``) in the form the shared pipeline takes."""

from __future__ import annotations

import cv2
import numpy as np

from loop_features.pipeline import Features


class SiftExtractor:
    """``extractor(image_bgr, mask) -> Features`` with OpenCV's SIFT.

    Keypoint angles are converted to radians; OpenCV measures them in the image frame (y down),
    which is LOOP's ``atan2`` convention. Descriptors are optionally RootSIFT (L1-normalised,
    square-rooted: Arandjelovic and Zisserman 2012), compared with L2.

    :param nfeatures: keep the best N keypoints (0: all).
    :param contrast_threshold: SIFT's contrast threshold (lower: more keypoints on faint texture).
    :param edge_threshold: SIFT's edge threshold.
    :param sigma: Gaussian of the first octave.
    :param rootsift: use RootSIFT descriptors.
    """

    has_scale = True
    descriptor_size = 128

    def __init__(self, nfeatures: int = 0, contrast_threshold: float = 0.04,
                 edge_threshold: float = 10.0, sigma: float = 1.6, rootsift: bool = True):
        self.params = dict(nfeatures=int(nfeatures), contrastThreshold=float(contrast_threshold),
                           edgeThreshold=float(edge_threshold), sigma=float(sigma))
        self.rootsift = bool(rootsift)
        self._sift = cv2.SIFT_create(**self.params)

    def __call__(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        """:param image: ``(H, W, 3)`` uint8 BGR; :param mask: optional ``(H, W)`` uint8."""
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        kps, desc = self._sift.detectAndCompute(gray, mask)
        if not kps:
            return Features(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128)))
        pts = np.array([k.pt for k in kps], np.float64)
        ang = np.deg2rad(np.array([k.angle for k in kps], np.float64))
        size = np.array([k.size for k in kps], np.float64)
        desc = desc.astype(np.float32)
        if self.rootsift:
            desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-9))
        return Features(pts, ang, size, desc)
