"""Moved to :mod:`loop_core.kit.backbone_weights` (the public kit for plugin authors); this name stays importable."""

import sys

from loop_core.kit import backbone_weights as _moved

sys.modules[__name__] = _moved
