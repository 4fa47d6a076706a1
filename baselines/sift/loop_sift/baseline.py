"""The SIFT baseline: OpenCV SIFT in the shared Hough + rigid RANSAC pipeline (paper 4.D)."""

from __future__ import annotations

from loop_features.pipeline import DEFAULTS, FeatureDetector
from loop_core.registry import plugin_options
from loop_sift.extractor import SiftExtractor

#: The ``detector=sift`` config (the pipeline's keys, then SIFT's own). Tuned on the demo
#: data's *training* scenes only (docs/baselines.md).
CONFIG = {
    **DEFAULTS,
    "ratio": 0.8,
    "min_votes": 3,
    "min_inliers": 4,
    "min_score": 0.03,          # 4 inliers of a 250-feature template is chance, of a 20 is not
    "ransac_px": 4.0,
    "views_per_class": 8,       # up to one labelled frame per training scene (7 in the demo)
    "sift_nfeatures": 0,
    "sift_contrast_threshold": 0.02,
    "sift_edge_threshold": 10.0,
    "sift_sigma": 1.6,
    "rootsift": True,
}


def build_sift(num_classes: int, cfg=None) -> FeatureDetector:
    """``factory(num_classes, cfg)`` of the ``sift`` baseline (see ``loop_core.hookspecs``)."""
    cfg = plugin_options(cfg, CONFIG, "sift")
    extractor = SiftExtractor(cfg["sift_nfeatures"], cfg["sift_contrast_threshold"],
                              cfg["sift_edge_threshold"], cfg["sift_sigma"], cfg["rootsift"])
    return FeatureDetector(num_classes, cfg, extractor)
