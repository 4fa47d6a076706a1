"""The BOLD baseline: LSD segments + BOLD descriptors in the shared pipeline (paper 4.D)."""

from __future__ import annotations

from loop_bold.extractor import BoldExtractor
from loop_features.pipeline import DEFAULTS, FeatureDetector
from loop_core.registry import plugin_options

#: The ``detector=bold`` config (the pipeline's keys, then BOLD's own). Tuned on the demo
#: data's *training* scenes only (docs/baselines.md).
CONFIG = {
    **DEFAULTS,
    "ratio": 0.98,               # the class margin: nearest of another class >= 2% farther
    "max_matches_per_feature": 3,
    "min_votes": 3,
    "min_inliers": 4,
    "ransac_px": 4.0,
    "ransac_angle_deg": 10.0,
    "hough_log2_scale": 0.35,   # BOLD has no feature scale: votes at 5 scales of the range
    "refine_lines": True,
    "views_per_class": 8,       # up to one labelled frame per training scene (7 in the demo)
    "bold_k": [5, 10, 20],
    "bold_bins": 12,
    "bold_min_length": 6.0,     # pixels (of the original image)
    "lsd_scale": 0.8,
    "bold_blur": 0.0,
    "bold_both_polarities": True,
    "bold_upscale": 2.0,        # LSD on the image enlarged 2x: parts are 60-150 px long
    "bold_min_contrast": 5.0,   # grey levels per pixel across a segment
}


def build_bold(num_classes: int, cfg=None) -> FeatureDetector:
    """``factory(num_classes, cfg)`` of the ``bold`` baseline (see ``loop_core.hookspecs``)."""
    cfg = plugin_options(cfg, CONFIG, "bold")
    extractor = BoldExtractor(list(cfg["bold_k"]), cfg["bold_bins"], cfg["bold_min_length"],
                              cfg["lsd_scale"], cfg["bold_blur"],
                              cfg["bold_both_polarities"], cfg["bold_upscale"],
                              cfg["bold_min_contrast"])
    return FeatureDetector(num_classes, cfg, extractor)
