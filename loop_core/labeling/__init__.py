"""Video auto-labelling from one hand-labelled frame (paper section 3.C).

``propagate(frames, obb0, cls0)`` (public API, docs/architecture.md) moves the boxes of frame 0 through a video
by the camera motion estimated with ORB features; ``propagate_with_quality`` also yields the
per-frame :class:`QualityRecord`. ``loop label`` (``loop_core.commands.label``) runs it on video
files and folders (``loop_core.labeling.runner``).
"""

from loop_core.labeling.propagate import Options, Propagator, propagate, propagate_with_quality
from loop_core.labeling.quality import QualityRecord, Rules, summarize

__all__ = ["Options", "Propagator", "QualityRecord", "Rules", "propagate",
           "propagate_with_quality", "summarize"]
