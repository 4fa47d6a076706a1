"""The detection pipeline shared by the handcrafted baselines (``loop-sift``, ``loop-bold``):
features -> ratio-test matches -> generalised Hough votes -> rigid RANSAC -> verification -> NMS.

A library of the baselines, not a plugin (no entry point): it lives beside them, in their own
room, and the core knows nothing of it. See :mod:`loop_features.pipeline` and docs/baselines.md.
"""
