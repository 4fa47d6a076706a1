"""Moved to :mod:`loop_core.kit.testing` (the public kit for plugin authors); this name stays importable."""

import sys

from loop_core.kit import testing as _moved

sys.modules[__name__] = _moved
