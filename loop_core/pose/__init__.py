"""The pose stage: precise poses from coarse detections (template alignment per part).

* :mod:`loop_core.pose.warp` - the similarity between a part's template frame and the image;
* :mod:`loop_core.pose.align` - Gauss-Newton alignment of a two-channel template (intensity of the
  top face, edges of the silhouette), coarse to fine, robust;
* :mod:`loop_core.pose.templates` - templates learnt from the labelled training frames;
* :mod:`loop_core.pose.stage` - :class:`PoseRefiner`: both headings for order-1 parts, accept or
  fail each fit, merge what converged onto one part. See docs/pose.md.
"""

from loop_core.pose.stage import PoseConfig, PoseRefiner, learn_refiner

__all__ = ["PoseConfig", "PoseRefiner", "learn_refiner"]
